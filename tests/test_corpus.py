"""The procedural corpus: seeded, split once, every family in both halves (no rendering here)."""
import numpy as np
import pytest

from glossscan_core import corpus
from glossscan_core.errors import SimulatorError


def test_a_seed_always_draws_the_same_sheet():
    a, b = corpus.corpus_sheet(11, 64), corpus.corpus_sheet(11, 64)
    assert np.array_equal(a.height, b.height) and np.array_equal(a.albedo, b.albedo)
    assert corpus.spec_digest(a) == corpus.spec_digest(b) != corpus.spec_digest(corpus.corpus_sheet(12, 64))


def test_the_split_holds_every_family_in_both_halves():
    entries = corpus.entries()
    assert len(entries) == corpus.DEFAULT_SHEETS >= 40
    for half in corpus.SPLITS:
        part = [e for e in entries if e.split == half]
        assert len(part) >= 20
        assert {e.relief for e in part} == set(corpus.RELIEF_FAMILIES)
        assert {e.colour for e in part if not e.gold} == set(corpus.COLOUR_FAMILIES)
        assert any(e.gold for e in part)
    # fixed once by seed: a larger corpus keeps each seed's half
    assert [e.split for e in corpus.entries(20)] == [e.split for e in entries[:20]]


def test_sheets_stay_within_the_families_ranges():
    for seed in range(corpus.DEFAULT_SHEETS):
        e, spec = corpus.entry(seed), corpus.corpus_sheet(seed, 96)
        assert corpus.max_slope_deg(spec) <= corpus.MAX_SLOPE_DEG + 0.5
        if e.relief == "flat":
            assert not spec.height.any()
        for m in spec.materials:
            assert corpus.SIGMA_RANGE[0] <= m.sigma <= corpus.SIGMA_RANGE[1] or e.gold
            assert 8 * m.sigma**2 * m.k <= corpus.MAX_GLOSSY_COLOUR + 1e-3
        if e.uniform:
            assert len(spec.materials) == 1 and np.ptp(spec.albedo.reshape(-1, 3), axis=0).max() < 1e-6


def test_families_filter_and_unknown_names():
    gold = corpus.entries(families=["gold"])
    assert gold and all(e.gold for e in gold)
    assert all("ridges" == e.relief for e in corpus.entries(families=["ridges"]))
    with pytest.raises(SimulatorError, match="unknown corpus family"):
        corpus.entries(families=["glitter"])
