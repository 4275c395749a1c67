"""A slice of the procedural corpus in Cycles (bpy module): two tuning-half sheets at 128 px, three lights.

Bounds are set from measured results (bpy 5.0.1, Cycles CPU), quoted beside each.
"""
import json

import bpy  # noqa: F401  (make setup installs it: a missing bpy is a failure, not a skip)

import corpus as corpus_script


def test_a_corpus_slice_renders_reconstructs_and_meets_its_bounds(tmp_path, capsys):
    argv = ["--out", str(tmp_path / "report"), "--cache", str(tmp_path / "cache"), "--seeds", "14,22",
            "--split", "tune", "--geometries", "three-light", "--size", "128", "--samples", "8"]
    assert corpus_script.main(argv) == 0
    rows = {r["sheet"]: r for r in json.loads((tmp_path / "report" / "results.json").read_text())["rows"]}
    gold, paper = rows["s014-sparse-bumps-gold"], rows["s022-dense-bumps-print"]
    assert gold["status"] == paper["status"] == "ok" and gold["method"] == "psn"
    # a uniform gold sticker is one region; a print of ink on paper is two
    assert gold["regions"] == 1 and paper["regions"] == 2
    # measured: gold 0.84°, ΔE 0.76; print 0.34°, ΔE 0.62
    assert gold["normal_mean"] < 1.0 and gold["albedo_de_mean"] < 1.5
    assert paper["normal_mean"] < 0.8 and paper["albedo_de_mean"] < 1.2
    # a rerun reconstructs from the cache: nothing is rendered again
    assert corpus_script.main(argv) == 0
    again = json.loads((tmp_path / "report" / "results.json").read_text())["rows"]
    assert all(r["render_s"] == 0.0 for r in again)
    assert "corpus: wrote" in capsys.readouterr().out
