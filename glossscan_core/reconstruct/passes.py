"""Reading a session's calibrated passes: whole, for the global estimators, or in bands of rows."""
#: rows per band when reading passes; bounds the working memory per stage.
BAND_ROWS = 512


def read_whole(p, readers, clipped_counts):
    """(values (H, W, C) float32, valid (H, W) bool) of pass ``p`` read whole through ``readers``;
    its clipped pixels are added to ``clipped_counts[p.file.name]``."""
    values, clipped = readers[p.index].read(slice(None))
    clipped_counts[p.file.name] = clipped_counts.get(p.file.name, 0) + int(clipped.sum())
    return values, ~clipped
