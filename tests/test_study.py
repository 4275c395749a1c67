"""The §5 simulation study, in its quick form: deterministic files, every method through reconstruct."""
import json

import pytest

from glossscan_core.normals import METHODS
from glossscan_core.cli import main
from glossscan_core.errors import OutputExistsError
from glossscan_core.study import SETUPS, StudyConfig, gonio_truth, render_figures, render_report, run_case, simulate
from glossscan_core.synthetic import gaussian_sheet


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    assert main(["simulate", "--out", str(out), "--seed", "3", "--quick", "--quiet"]) == 0
    return out


def test_study_writes_report_results_and_figures(study):
    for name in ("report.md", "results.json", "figure6.png", "figure7.png"):
        assert (study / name).is_file()
    assert (study / "figure6.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (study / "report.md").read_text()
    for heading in ("Table 1", "Figure 6", "Figure 7", "Table 2"):
        assert heading in report
    for paper in ("11.4", "33.3", "5.7", "15.3", "4.5", "13.0"):   # the paper's Table 1 beside ours
        assert paper in report


def test_study_measures_every_available_method(study):
    results = json.loads((study / "results.json").read_text())
    available = {key for key, method, *_ in SETUPS if method in METHODS}
    assert set(results["methods_available"]) == available
    for key, method, *_ in SETUPS:
        rows = results["table1"]["8"][key]
        assert len(rows) == 2                          # one bump and several bumps in the quick study
        if method not in METHODS:
            assert all(r["available"] is False for r in rows)
            assert "not available" in (study / "report.md").read_text()
    # three lights and rotate-and-rescan with joint refinement, quick study (32 px, 8 bit):
    # measured mean 0.23° / 0.20°, max ≤ 2.3°; σ, k within 2 % of 0.2, 0.3
    for key in ("psn", "rotate"):
        s = results["summary"][key]["8bit"]
        assert s["mean_deg"] < 1.0 and s["max_deg"] < 6.5
        assert results["summary"][key]["meets_normal_target"]
    # two lamps (joint in-plane fit of σ, k, albedo and normals before the solve), quick study:
    # measured mean 0.48° / max 3.96°; σ, k within 3.9 % over Figures 6 and 7
    ps2 = results["summary"]["ps2"]
    assert ps2["8bit"]["mean_deg"] < 1.0 and ps2["8bit"]["max_deg"] < 6.5 and ps2["meets_normal_target"]
    assert ps2["gloss_worst_rel_error"] < 0.08
    gold = results["table2"]
    assert abs(gold["truth_gonio_fit"]["sigma"] / 0.57 - 1) < 0.05   # measured 0.566
    assert abs(gold["psn"]["sigma"] / gold["truth_gonio_fit"]["sigma"] - 1) < 0.1   # measured 0.571


def test_study_is_deterministic(study, tmp_path):
    """The same case gives the same numbers, and the files follow from results.json alone."""
    results = json.loads((study / "results.json").read_text())
    assert (study / "report.md").read_text() == render_report(results)
    figures = render_figures(results)
    for name in ("figure6.png", "figure7.png"):
        assert figures[name] == (study / name).read_bytes(), name
    cfg = StudyConfig.quick_config(seed=3)
    sheet = gaussian_sheet((cfg.size, cfg.size), cfg.dpi, cfg.variances_mm2[0], cfg.amplitude_mm, sigma=cfg.sigma, k=cfg.k)
    setup = next(s for s in SETUPS if s[0] == "psn")
    case = [s[0] for s in SETUPS].index("psn") * (len(cfg.variances_mm2) + 1) + 1   # its number in run_study
    again = run_case(sheet, setup, 8, cfg.seed + case, tmp_path / "case")
    first = results["table1"]["8"]["psn"][0]
    assert again["mean_deg"] == first["mean_deg"] and again["sigma"] == first["sigma"]


def test_refuses_to_overwrite_without_force(study):
    with pytest.raises(OutputExistsError, match="--force"):
        simulate(study, quick=True)


def test_gonio_truth_recovers_the_rendered_material():
    sigma, k, rho = gonio_truth(0.3, 0.2, [0.6, 0.5, 0.4], bit_depth=16)
    assert abs(sigma - 0.3) < 0.01 and abs(k - 0.2) < 0.01       # measured 0.2978, 0.1963
    assert max(abs(a - b) for a, b in zip(rho, [0.6, 0.5, 0.4])) < 0.01
    assert StudyConfig.quick_config().size < StudyConfig().size


def test_two_lamp_16_bit_several_bumps(tmp_path):
    """The full study's 16-bit several-bumps case (case 36, seed 0): 16.7° mean / 39.1° max before the
    joint in-plane fit (a curl-chosen albedo 8 % high put n_x off everywhere, and its sign followed)."""
    cfg = StudyConfig()
    sheet = gaussian_sheet((cfg.size, cfg.size), cfg.dpi, 0.6 * min(cfg.variances_mm2[-1], 2.0), cfg.amplitude_mm,
                           centres=((0.3, 0.3), (0.7, 0.35), (0.5, 0.72), (0.22, 0.75)), sigma=cfg.sigma, k=cfg.k)
    setup = next(s for s in SETUPS if s[0] == "ps2")
    case = len(SETUPS) * (len(cfg.variances_mm2) + 1) + 2 * (len(cfg.variances_mm2) + 1)   # its number in run_study
    r = run_case(sheet, setup, 16, cfg.seed + case, tmp_path / "case")
    # measured 0.74° / 3.50°, σ 0.2010, k 0.2924
    assert r["mean_deg"] < 1.5 and r["max_deg"] < 6.0
    assert abs(r["sigma"] / cfg.sigma - 1) < 0.05 and abs(r["k"] / cfg.k - 1) < 0.06
