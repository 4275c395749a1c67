"""Reading a session's calibrated passes: whole, for the global estimators, or in bands of rows."""
from ..registration import register_passes
from ..session import open_pass
from .validate import check_passes, usable_values
#: rows per band when reading passes; bounds the working memory per stage.
BAND_ROWS = 512
#: the sheet width up to which chunks of work take whole numbers of rows as given (A4 at 600 dpi)
REFERENCE_WIDTH = 4960


def chunk_rows(width, rows=BAND_ROWS // 4):
    """Rows of a ``width`` px sheet that a chunk of work takes at a time: ``rows``, fewer on a sheet
    wider than REFERENCE_WIDTH, so that a chunk's temporaries never outgrow ``rows`` × 4960 pixels."""
    return max(1, min(rows, rows * REFERENCE_WIDTH // max(int(width), 1)))


def read_whole(p, readers, clipped_counts):
    """(values (H, W, C) float32, valid (H, W) bool) of pass ``p`` read whole through ``readers``;
    its clipped pixels are added to ``clipped_counts[p.file.name]``."""
    values, clipped = readers[p.index].read(slice(None))
    clipped_counts[p.file.name] = clipped_counts.get(p.file.name, 0) + int(clipped.sum())
    return values, ~clipped


def open_readers(plan):
    """The pass readers of a reconstruction :class:`~glossscan_core.normals.Plan`, as every stage reads
    them: calibrated, with unusable values flagged as clipped (:mod:`.validate`, after checking that
    every pass used holds a usable, lit pixel), turned passes turned back and registered passes
    warped onto the first pass's grid. Returns (readers by pass index, registration report)."""
    readers = {p.index: open_pass(plan.scan, p) for p in plan.scan.passes}
    check_passes(plan.session, readers)
    return register_passes(plan.scan, usable_values(readers), plan.registration)
