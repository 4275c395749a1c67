"""Reading a session's calibrated passes, whole or in bands of rows.
"""
#: rows per band when reading passes; bounds the working memory per stage.
BAND_ROWS = 512


def _bands(height, rows=BAND_ROWS):
    for start in range(0, height, rows):
        yield slice(start, min(start + rows, height))


def read_whole(p, readers, clipped_counts):
    values, clipped = readers[p.index].read(slice(None))
    clipped_counts[p.file.name] = clipped_counts.get(p.file.name, 0) + int(clipped.sum())
    return values, ~clipped
