"""The paper's simulation study (§5), reproduced: ``glossscan simulate --out DIR --seed N``.

Surfaces are Gaussian bumps (Figure 5: one bump over a sweep of its variance, and several bumps)
with uniform albedo and gloss. Each is scanned by the forward model (:mod:`glossscan_core.synthetic`)
under the scanner geometries of Figure 1 — one lamp + reflector, two lamps + reflector, three point
lights + reflector — and by rotate-and-rescan (the one-lamp scanner, the sheet turned 0/90/180/270°),
with shot and read noise and 8- or 16-bit quantisation, and reconstructed by
``reconstruct(session, out, method=...)``, so the study measures what users get.

Outputs: ``report.md`` (Table 1 beside the paper's numbers, Figure 6 and 7 data, Table 2 for a
synthetic gold sticker), ``results.json`` (every number), ``figure6.png``, ``figure7.png``.
Deterministic for a seed: no timings or paths in the files.
"""
import io
import json
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import GlossScanError
from .geometry import angular_error_deg
from .gloss.fit import fit_gonio_series
from .imageio import atomic_write_bytes, atomic_write_text
from .maps import MapSet
from .normals import METHODS
from .outputs import claim_output, writing
from .reconstruct import reconstruct
from .synthetic import (
    gaussian_sheet,
    gonio_lights,
    on_platen,
    sheet_mask,
    simulate_scan,
    synthetic_sheet,
    write_synthetic_session,
)

#: (key, pipeline method, geometry, label, images used for the normals) — Table 1's rows, plus ours.
SETUPS = (
    ("sfs", "sfs", "one-lamp", "Shape from shading", 1),
    ("ps2", "ps2", "two-lamp", "Photometric stereo, two lamps", 2),
    ("psn", "psn", "three-light", "Photometric stereo, three lights", 3),
    ("rotate", "psn", "rotate-and-rescan", "Rotate-and-rescan (one lamp, sheet turned 4×)", 4),
)
#: Table 1 of the paper: mean and max normal error, degrees.
PAPER_TABLE1 = {"sfs": (11.4, 33.3), "ps2": (5.7, 15.3), "psn": (4.5, 13.0)}
#: the targets at 8 bit with noise: mean ≤ half the paper's (SFS: ≤ the paper's two-lamp), max ≤ half.
TARGET_MEAN = {"sfs": 5.7, "ps2": 2.9, "psn": 2.3, "rotate": 2.3}
TARGET_MAX = {"sfs": 33.3 / 2, "ps2": 15.3 / 2, "psn": 13.0 / 2, "rotate": 13.0 / 2}
#: Table 2 of the paper (gold sticker): σ, k per method and the ground truth.
PAPER_TABLE2 = {"sfs": (1.03, 0.49), "ps2": (0.53, 0.69), "psn": (0.59, 0.47), "truth": (0.57, 0.41)}
#: rotate-and-rescan sheets lie on the platen lid with this margin (px); errors skip 2 px more.
MARGIN_PX = 10


@dataclass
class StudyConfig:
    """What the study runs. Defaults: a few minutes on 2 cores; :func:`quick_config` for tests (< 30 s)."""

    size: int = 64
    dpi: float = 300.0
    amplitude_mm: float = 0.4
    variances_mm2: tuple = (0.25, 0.5, 1.0, 2.0, 4.0)
    sigma: float = 0.2
    k: float = 0.3
    sweep: tuple = (0.1, 0.3, 0.5, 0.7, 0.9)
    bit_depths: tuple = (8, 16)
    seed: int = 0
    quick: bool = False
    gold: dict = field(default_factory=lambda: {"sigma": 0.57, "k": 0.41, "albedo": [0.55, 0.42, 0.12]})

    @classmethod
    def quick_config(cls, seed=0):
        return cls(size=32, variances_mm2=(1.0,), sweep=(0.5,), bit_depths=(8,), seed=seed, quick=True)


def _sheet_error_mask(shape, rotate):
    return sheet_mask(shape, MARGIN_PX + 2) if rotate else np.ones(shape, bool)


def run_case(maps, setup, bit_depth, seed, work):
    """Scan ``maps`` with one setup of SETUPS, reconstruct, and measure: a dict of results.

    ``available`` is False while the method is not in ``METHODS``; a GlossScanError of
    the pipeline is reported as ``error``.
    """
    key, method, geometry, _, _ = setup
    if method not in METHODS:
        return {"available": False}
    rotate = geometry == "rotate-and-rescan"
    sheet = on_platen(maps, MARGIN_PX) if rotate else maps
    work.mkdir(parents=True, exist_ok=True)
    session = write_synthetic_session(sheet, work / "session", geometry, bit_depth, seed=seed, truth=False)
    try:
        report = reconstruct(session, work / "maps", method=method, force=True)
    except GlossScanError as exc:
        return {"available": True, "error": str(exc)}
    result = MapSet.read(work / "maps", ("normal", "labels"))
    mask = _sheet_error_mask(result.shape, rotate)
    err = angular_error_deg(result.normal, sheet.normal)[mask]
    labels = result.labels
    region = int(np.bincount(labels[mask].ravel()).argmax())   # the sheet's region
    fit = next(r for r in report["regions"] if r["label"] == region)
    matte = bool(fit.get("matte"))        # no lobe found: no σ, k estimate (shown as –)
    jr = report.get("joint_refinement") or {}
    return {"available": True, "mean_deg": float(err.mean()), "max_deg": float(err.max()),
            "p95_deg": float(np.percentile(err, 95)), "matte": matte,
            "sigma": None if matte else fit.get("sigma"), "k": None if matte else fit.get("k"),
            "method_reason": report["method_reason"],
            "refinement_iterations": max((g["per_iteration"][-1]["iterations"] for g in jr.get("regions", [])
                                           if g["per_iteration"]), default=0)}


def gonio_truth(sigma, k, albedo, bit_depth=16, seed=0, size=32):
    """σ and k "as the paper found them" (§6): a flat patch of the material lit from −40° to 40° in 5°
    steps, the full model (Lambert + simplified Torrance–Sparrow, eq. 1) fitted to the mean pixel values.
    Returns (σ, k, ρ per channel)."""
    patch = synthetic_sheet("flat", (size, size), 300.0, sigma=sigma, k=k)
    patch.albedo[:] = np.asarray(albedo, np.float32)
    lights = gonio_lights()
    exposure = 0.5
    images = simulate_scan(patch, lights, bit_depth, exposure, seed=seed)
    top = (1 << bit_depth) - 1
    values = np.array([img.reshape(-1, 3).mean(axis=0) / top / exposure for img in images])   # (17, 3)
    return fit_gonio_series(values, lights)


def run_study(config, work, progress=print):
    """Every case of the study; returns the results dict (what results.json holds)."""
    cfg = config
    size = (cfg.size, cfg.size)
    shapes = [(f"one bump, variance {v:g} mm²", gaussian_sheet(size, cfg.dpi, v, cfg.amplitude_mm, sigma=cfg.sigma, k=cfg.k))
              for v in cfg.variances_mm2]
    several = gaussian_sheet(size, cfg.dpi, 0.6 * min(cfg.variances_mm2[-1], 2.0), cfg.amplitude_mm,
                             centres=((0.3, 0.3), (0.7, 0.35), (0.5, 0.72), (0.22, 0.75)), sigma=cfg.sigma, k=cfg.k)
    shapes.append(("several bumps", several))
    results = {"config": asdict(cfg), "methods_available": [s[0] for s in SETUPS if s[1] in METHODS],
               "table1": {}, "figure6": {}, "figure7": {"sigma": {}, "k": {}}, "table2": {}}
    case = 0
    for bits in cfg.bit_depths:
        for setup in SETUPS:
            rows = []
            for name, maps in shapes:
                case += 1
                r = run_case(maps, setup, bits, cfg.seed + case, work / f"c{case}")
                rows.append({"shape": name, **r})
            results["table1"].setdefault(str(bits), {})[setup[0]] = rows
            progress(f"table 1, {bits} bit, {setup[0]}: done")
    # Figure 6 = the variance sweep of Table 1 at the first bit depth (8 bit with noise)
    first = str(cfg.bit_depths[0])
    for setup in SETUPS:
        rows = results["table1"][first][setup[0]][:len(cfg.variances_mm2)]
        results["figure6"][setup[0]] = [{"variance_mm2": v, "sigma": r.get("sigma"), "k": r.get("k")}
                                        for v, r in zip(cfg.variances_mm2, rows)]
    # Figure 7: the several-bumps sheet with the true σ, then k, swept 0.1…0.9
    for which in ("sigma", "k"):
        for setup in SETUPS:
            rows = []
            for value in cfg.sweep:
                case += 1
                sig, kk = (value, cfg.k) if which == "sigma" else (cfg.sigma, value)
                maps = gaussian_sheet(size, cfg.dpi, 0.6 * min(cfg.variances_mm2[-1], 2.0), cfg.amplitude_mm,
                                      centres=((0.3, 0.3), (0.7, 0.35), (0.5, 0.72), (0.22, 0.75)), sigma=sig, k=kk)
                r = run_case(maps, setup, cfg.bit_depths[0], cfg.seed + case, work / f"c{case}")
                rows.append({"true": value, "sigma": r.get("sigma"), "k": r.get("k"), "available": r["available"],
                             "mean_deg": r.get("mean_deg"), "error": r.get("error")})
            results["figure7"][which][setup[0]] = rows
        progress(f"figure 7, {which} sweep: done")
    # Table 2: a synthetic gold sticker (embossed bumps), truth from the −40…40° series
    g = cfg.gold
    t_sigma, t_k, t_rho = gonio_truth(g["sigma"], g["k"], g["albedo"], seed=cfg.seed)
    sticker = synthetic_sheet("bumps", size, cfg.dpi, sigma=g["sigma"], k=g["k"], seed=cfg.seed + 11)
    sticker.albedo[:] = np.asarray(g["albedo"], np.float32)
    results["table2"] = {"rendered": {"sigma": g["sigma"], "k": g["k"]},
                         "truth_gonio_fit": {"sigma": t_sigma, "k": t_k, "albedo": t_rho}}
    for setup in SETUPS:
        case += 1
        r = run_case(sticker, setup, cfg.bit_depths[0], cfg.seed + case, work / f"c{case}")
        results["table2"][setup[0]] = r
    progress("table 2: done")
    results["summary"] = summarise(results)
    return results


def _agg(rows):
    ok = [r for r in rows if r.get("available") and "mean_deg" in r]
    if not ok:
        return None
    return {"mean_deg": float(np.mean([r["mean_deg"] for r in ok])), "max_deg": float(np.max([r["max_deg"] for r in ok])),
            "shapes": len(ok), "failed": len(rows) - len(ok)}


def _gloss_error(rows, truth_sigma, truth_k):
    rel = [max(abs(r["sigma"] / truth_sigma - 1), abs(r["k"] / truth_k - 1)) for r in rows
           if r.get("sigma") is not None and r.get("k") is not None]
    return float(max(rel)) if rel else None


def summarise(results):
    """Table 1 per method and bit depth (average over shapes of the mean error, max over shapes of the
    max), the targets, and the worst relative σ/k error per method over Figures 6 and 7."""
    cfg = results["config"]
    out = {}
    for bits, methods in results["table1"].items():
        for key, rows in methods.items():
            out.setdefault(key, {})[f"{bits}bit"] = _agg(rows)
    for key in out:
        eight = out[key].get(f"{cfg['bit_depths'][0]}bit")
        worst = []
        f6 = _gloss_error(results["figure6"][key], cfg["sigma"], cfg["k"])
        if f6 is not None:
            worst.append(f6)
        for which in ("sigma", "k"):
            for r in results["figure7"][which][key]:
                ts, tk = (r["true"], cfg["k"]) if which == "sigma" else (cfg["sigma"], r["true"])
                e = _gloss_error([r], ts, tk)
                if e is not None:
                    worst.append(e)
        out[key]["gloss_worst_rel_error"] = max(worst) if worst else None
        if eight:
            out[key]["target_mean_deg"] = TARGET_MEAN[key]
            out[key]["target_max_deg"] = round(TARGET_MAX[key], 2)
            out[key]["meets_normal_target"] = eight["mean_deg"] <= TARGET_MEAN[key] and eight["max_deg"] <= TARGET_MAX[key]
    return out


# --------------------------------------------------------------------------- report
def _fmt(x, digits=2):
    return "–" if x is None else f"{x:.{digits}f}"


def render_report(results):
    """The markdown report of a study (deterministic)."""
    cfg = results["config"]
    s = results["summary"]
    labels = {key: label for key, _, _, label, _ in SETUPS}
    images = {key: n for key, _, _, _, n in SETUPS}
    bits = [f"{b}bit" for b in cfg["bit_depths"]]
    lines = ["# GlossScan simulation study (paper §5)", "",
             f"`glossscan simulate --seed {cfg['seed']}{' --quick' if cfg['quick'] else ''}` — sheets of "
             f"{cfg['size']}×{cfg['size']} px at {cfg['dpi']:g} dpi, Gaussian bumps of amplitude {cfg['amplitude_mm']} mm "
             f"(variances {', '.join(f'{v:g}' for v in cfg['variances_mm2'])} mm², and several bumps), uniform albedo, "
             f"σ = {cfg['sigma']}, k = {cfg['k']}; lamps at 45°, reflector at 0−5°; read and shot noise, "
             f"{' and '.join(str(b) for b in cfg['bit_depths'])}-bit quantisation. Every method runs through "
             "`reconstruct`. Errors are angles between estimated and true normals over the sheet.", "",
             "## Table 1 — error of normal vector estimation (°)", "",
             "| method | images | paper mean | paper max | " + " | ".join(f"{b} mean | {b} max" for b in bits)
             + " | target mean / max (8 bit) | met |",
             "|---|---:|---:|---:|" + "---:|---:|" * len(bits) + "---|---|"]
    for key in labels:
        paper = PAPER_TABLE1.get(key, (None, None))
        cells = []
        for b in bits:
            a = s[key].get(b)
            cells += ["not available", ""] if a is None else [_fmt(a["mean_deg"]), _fmt(a["max_deg"])]
        met = s[key].get("meets_normal_target")
        lines.append(f"| {labels[key]} | {images[key]} | {_fmt(paper[0], 1)} | {_fmt(paper[1], 1)} | " + " | ".join(cells)
                     + f" | {TARGET_MEAN[key]:.1f} / {TARGET_MAX[key]:.2f} | {'–' if met is None else ('yes' if met else 'no')} |")
    lines += ["", "Mean: the average over the shapes of each shape's mean error (as the paper: \"we take an average "
              "of error at each shape\"); max: the largest error over all shapes.", "",
              "Per shape (first bit depth):", "",
              "| shape | " + " | ".join(labels[k] for k in labels) + " |", "|---|" + "---|" * len(labels)]
    first = str(cfg["bit_depths"][0])
    shapes = [r["shape"] for r in results["table1"][first][next(iter(labels))]]
    for i, name in enumerate(shapes):
        cells = []
        for key in labels:
            r = results["table1"][first][key][i]
            cells.append("not available" if not r.get("available") else
                         (f"error: {r['error'][:60]}" if "error" in r else f"{r['mean_deg']:.2f} / {r['max_deg']:.1f}"))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "## Figure 6 — σ and k against the variance of the shape", "", "![Figure 6](figure6.png)", "",
              "| variance mm² | " + " | ".join(f"{labels[k]} σ, k" for k in labels) + " |", "|---:|" + "---|" * len(labels)]
    for i, v in enumerate(cfg["variances_mm2"]):
        lines.append(f"| {v:g} | " + " | ".join(f"{_fmt(results['figure6'][k][i]['sigma'], 3)}, {_fmt(results['figure6'][k][i]['k'], 3)}"
                                                 for k in labels) + " |")
    lines += ["", f"Truth: σ = {cfg['sigma']}, k = {cfg['k']}. A dash: no estimate (the fit found the region matte, "
              "or the method is not available).", "",
              "## Figure 7 — σ and k estimated while the true σ and k sweep", "", "![Figure 7](figure7.png)", ""]
    for which, other in (("sigma", f"k = {cfg['k']}"), ("k", f"σ = {cfg['sigma']}")):
        lines += [f"True {which} swept, {other}:", "", f"| true {which} | " + " | ".join(f"{labels[k]} σ, k" for k in labels) + " |",
                  "|---:|" + "---|" * len(labels)]
        for i, v in enumerate(cfg["sweep"]):
            lines.append(f"| {v:g} | " + " | ".join(
                f"{_fmt(results['figure7'][which][k][i]['sigma'], 3)}, {_fmt(results['figure7'][which][k][i]['k'], 3)}"
                for k in labels) + " |")
        lines.append("")
    lines += ["Worst relative σ or k error over Figures 6 and 7 (target for two lamps and three lights: ≤ 10 %):", ""]
    for key in labels:
        w = s[key].get("gloss_worst_rel_error")
        lines.append(f"- {labels[key]}: {'–' if w is None else f'{100 * w:.1f} %'}")
    t2 = results["table2"]
    lines += ["", "## Table 2 — a synthetic gold sticker", "",
              f"Rendered with σ = {t2['rendered']['sigma']}, k = {t2['rendered']['k']} on embossed bumps; the ground "
              "truth is found as the paper found it: a flat patch lit from −40° to 40° in 5° steps, the model fitted "
              "to the series.", "",
              "| method | σ | k | paper σ | paper k | normal error mean / max ° |", "|---|---:|---:|---:|---:|---|"]
    for key in labels:
        r = t2[key]
        paper = PAPER_TABLE2.get(key, (None, None))
        if not r.get("available"):
            lines.append(f"| {labels[key]} | not available | | {_fmt(paper[0])} | {_fmt(paper[1])} | |")
        elif "error" in r:
            lines.append(f"| {labels[key]} | error | | {_fmt(paper[0])} | {_fmt(paper[1])} | {r['error'][:60]} |")
        else:
            lines.append(f"| {labels[key]} | {_fmt(r['sigma'], 3)} | {_fmt(r['k'], 3)} | {_fmt(paper[0])} | {_fmt(paper[1])} | "
                         f"{r['mean_deg']:.2f} / {r['max_deg']:.1f} |")
    gt = t2["truth_gonio_fit"]
    lines += [f"| Ground truth (−40…40° fit) | {gt['sigma']:.3f} | {gt['k']:.3f} | {PAPER_TABLE2['truth'][0]} | "
              f"{PAPER_TABLE2['truth'][1]} | |", ""]
    return "\n".join(lines) + "\n"


def _png(fig):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    return buf.getvalue()


def render_figures(results):
    """{"figure6.png": bytes, "figure7.png": bytes} (matplotlib, Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cfg = results["config"]
    labels = {key: label for key, _, _, label, _ in SETUPS}
    markers = dict(zip(labels, "osd^"))
    out = {}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, which, truth in ((axes[0], "sigma", cfg["sigma"]), (axes[1], "k", cfg["k"])):
        for key in labels:
            rows = results["figure6"][key]
            xs = [r["variance_mm2"] for r in rows if r[which] is not None]
            ys = [r[which] for r in rows if r[which] is not None]
            if xs:
                ax.plot(xs, ys, marker=markers[key], label=labels[key])
        ax.axhline(truth, ls="--", color="k", lw=1, label="truth")
        ax.set_xscale("log")
        ax.set_xlabel("variance of the shape (mm²)")
        ax.set_ylabel({"sigma": "roughness σ (rad)", "k": "specular reflectance k"}[which])
    axes[0].legend(fontsize=7)
    fig.suptitle("Figure 6: σ and k estimated against the variance of the shape")
    fig.tight_layout()
    out["figure6.png"] = _png(fig)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, which in ((axes[0], "sigma"), (axes[1], "k")):
        for key in labels:
            rows = results["figure7"][which][key]
            xs = [r["true"] for r in rows if r[which] is not None]
            ys = [r[which] for r in rows if r[which] is not None]
            if xs:
                ax.plot(xs, ys, marker=markers[key], label=labels[key])
        ax.plot([0, 1], [0, 1], ls="--", color="k", lw=1, label="ideal")
        name = {"sigma": "roughness σ", "k": "specular reflectance k"}[which]
        ax.set_xlabel(f"true {name}")
        ax.set_ylabel(f"estimated {name}")
    axes[0].legend(fontsize=7)
    fig.suptitle("Figure 7: σ and k estimated while the true σ and k each sweep")
    fig.tight_layout()
    out["figure7.png"] = _png(fig)
    plt.close(fig)
    return out


def simulate(out_dir, seed=0, quick=False, force=False, progress=print, config=None):
    """Run the study and write report.md, results.json, figure6.png and figure7.png into ``out_dir``
    (locked for the run; a non-empty folder only with ``force``, which replaces those files)."""
    cfg = config or (StudyConfig.quick_config(seed) if quick else StudyConfig(seed=seed))
    with claim_output(out_dir, kind="files", force=force, what="the study folder", progress=progress) as output:
        with tempfile.TemporaryDirectory(prefix="glossscan-simulate-") as work:
            results = run_study(cfg, Path(work), progress)
        output.check_again()
        out_dir = output.path
        with writing(out_dir):
            out_dir.mkdir(exist_ok=True)
            for name, data in render_figures(results).items():
                atomic_write_bytes(out_dir / name, data)
            atomic_write_text(out_dir / "results.json", json.dumps(results, indent=1, default=float) + "\n")
            atomic_write_text(out_dir / "report.md", render_report(results))
    return results
