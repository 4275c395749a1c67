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
