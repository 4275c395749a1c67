"""Band parallelism: results in order, the thread count from GLOSSSCAN_THREADS, a clear error for a bad one."""
import numpy as np
import pytest

from glossscan_core.errors import GlossScanError
from glossscan_core.parallel import chunks, map_chunks, thread_count


def test_chunks_cover_the_range_in_order():
    assert chunks(10, 4) == [slice(0, 4), slice(4, 8), slice(8, 10)]


@pytest.mark.parametrize("threads", ["1", "2", "3"])
def test_map_chunks_fills_every_band_in_order(monkeypatch, threads):
    monkeypatch.setenv("GLOSSSCAN_THREADS", threads)
    out = np.zeros(1000)
    starts = map_chunks(lambda s: (out.__setitem__(s, np.arange(s.start, s.stop)), s.start)[1], 1000, 64)
    assert starts == list(range(0, 1000, 64)) and (out == np.arange(1000)).all()


def test_bad_thread_count_is_refused(monkeypatch):
    monkeypatch.setenv("GLOSSSCAN_THREADS", "many")
    with pytest.raises(GlossScanError, match="GLOSSSCAN_THREADS"):
        thread_count()
    monkeypatch.setenv("GLOSSSCAN_THREADS", "2")
    assert thread_count() == 2


@pytest.mark.parametrize("threads, inner", [("2", 1), ("4", 2), ("5", 2)])
def test_map_chunks_inside_a_band_shares_out_only_that_bands_threads(monkeypatch, threads, inner):
    """Two bands on T threads: the map_chunks inside each band has T // 2 of them (1: its own thread)."""
    import threading
    from glossscan_core.parallel import available_threads
    monkeypatch.setenv("GLOSSSCAN_THREADS", threads)
    seen = []

    def band(rows):
        outer = threading.get_ident()
        parts = map_chunks(lambda s: (threading.get_ident(), available_threads()), 8, 1)
        seen.append((available_threads(), len({t for t, _ in parts}), outer in {t for t, _ in parts} or inner > 1))
        return rows

    assert map_chunks(band, 2, 1) == [slice(0, 1), slice(1, 2)]
    assert all(share == inner and used <= inner and ok for share, used, ok in seen)
    assert available_threads() == int(threads)        # outside any band: every thread again
