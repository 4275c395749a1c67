"""Measured figures in README.md and docs/*.md, generated from committed results files.

Every number that a script measures appears in the documentation only inside a marked block::

    <!-- figures:NAME source=FILE.json -->
    …generated text…
    <!-- /figures:NAME -->

NAME picks a renderer below (RENDERERS), FILE a results file under docs/results/ as the measuring
script wrote it. A marker counts only as a line of its own outside fenced code.

    python tools/docs_figures.py render            # rewrite every block from docs/results/*.json
    python tools/docs_figures.py --check           # exit 1 and list each block that differs
    python tools/docs_figures.py measure [--only demo,study]   # run the scripts, copy their results
    python tools/docs_figures.py collect NAME --from PATH      # take a results file measured elsewhere

``make docs-figures`` runs ``measure`` (``ONLY=…`` for some of them) and then ``render``.
Rendering needs only the JSON files: no Blender, no rendering, no measuring.
"""
import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path("docs") / "results"
#: the README's picture: the main job's print relit beside the truth (made by ``collect demo``)
PICTURE = Path("docs") / "images" / "relit-print.png"
PICTURE_MAX_BYTES = 300_000

OPEN = re.compile(r"^<!-- figures:(?P<name>[a-z0-9][a-z0-9-]*)(?P<attrs>(?: +[a-z]+=\S+)*) *-->$")
CLOSE = re.compile(r"^<!-- /figures:(?P<name>[a-z0-9][a-z0-9-]*) *-->$")
ATTR = re.compile(r"([a-z]+)=(\S+)")
FENCE = re.compile(r"^(```|~~~)")


# --------------------------------------------------------------------------- the measurements
@dataclass
class Measurement:
    """A script that measures, the results file it writes, and its name under docs/results/."""

    name: str
    command: list            # run from the repository root with the interpreter running this tool
    results: str             # what the script writes, relative to the repository root
    target: str              # file name under docs/results/
    minutes: str             # how long it takes, for the message
    needs_env: str | tuple = ""   # environment variable(s) without which the measurement is skipped
    note: str = ""


MEASUREMENTS = {m.name: m for m in (
    Measurement("demo", ["render_scripts/validate.py", "--out", "out/demo", "--cases", "print",
                         "--geometries", "three-light", "--size", "256"],
                "out/demo/results.json", "demo.json", "1–2 min",
                note="the main job (make run); also makes " + str(PICTURE)),
    Measurement("suite", ["render_scripts/validate.py", "--out", "out/validate", "--geometries",
                          "two-lamp,three-light,rotate-and-rescan"],
                "out/validate/results.json", "validate-suite.json", "20–30 min on 2 cores"),
    Measurement("study", ["-m", "glossscan_core.cli", "simulate", "--out", "out/simulation", "--seed", "0", "--force"],
                "out/simulation/results.json", "study.json", "≈ 3–4 min"),
    Measurement("diligent", ["benchmarks/diligent.py", "--json", "out/diligent.json"],
                "out/diligent.json", "diligent.json", "≈ 15 s", needs_env="GLOSSSCAN_DILIGENT",
                note="needs GLOSSSCAN_DILIGENT=DIR, the folder holding ballPNG/ and bearPNG/"),
    Measurement("peer", ["benchmarks/peer.py", "--json", "out/peer.json"],
                "out/peer.json", "peer.json", "≈ 1–3 min (once more to make the peer's venv)",
                needs_env=("GLOSSSCAN_DILIGENT", "GLOSSSCAN_PEER_RPS"),
                note="needs GLOSSSCAN_DILIGENT=DIR and GLOSSSCAN_PEER_RPS=DIR, the RobustPhotometricStereo folder"),
    Measurement("speed", ["benchmarks/speed.py", "--no-peer", "--json", "out/speed.json"],
                "out/speed.json", "speed.json", "a few minutes, ≈ 4 GB of memory"),
    Measurement("memory", ["benchmarks/memory.py", "--json", "out/memory.json"],
                "out/memory.json", "memory.json", "≈ 20–30 min on 2 cores, 6 GB of disk for the A3 passes"),
    Measurement("bands", ["benchmarks/bands.py", "--json", "out/bands.json"],
                "out/bands.json", "bands.json", "≈ 5 min on 2 cores"),
    Measurement("batch", ["benchmarks/batch.py", "--sessions", "2", "--joint", "with", "--json", "out/batch.json"],
                "out/batch.json", "batch.json", "≈ 3–5 min on 2 cores"),
    Measurement("colour", ["benchmarks/colour.py", "--json", "out/colour.json"],
                "out/colour.json", "colour.json", "≈ 1–2 min"),
    Measurement("hostile", ["benchmarks/hostile.py", "--json", "out/hostile.json"],
                "out/hostile.json", "hostile.json", "≈ 10 min on 2 cores",
                note="the hostile-input fuzzer, seed 0"),
    Measurement("exact-material", ["render_scripts/exact_material.py", "--out", "out/exact-material"],
                "out/exact-material/results.json", "exact-material.json",
                "≈ 2 min with the corpus's renders cached (out/corpus-cache), ≈ 5 min without",
                note="corpus checking-half sheets relit through the exact and the Principled material"),
    Measurement("corpus", ["render_scripts/corpus.py", "--out", "out/corpus-check", "--split", "check", "--jobs", "2",
                           "--relight", "three-light"],
                "out/corpus-check/results.json", "corpus.json", "≈ 30–45 min on 2 cores (renders kept in out/corpus-cache)",
                note="the checking half, which nothing was tuned on"),
    Measurement("blender-pictures", ["render_scripts/blender_pictures.py", "--json", "out/blender-pictures.json"],
                "out/blender-pictures.json", "blender-pictures.json", "≈ 1 min on 2 cores",
                note="the README's Blender pictures, docs/images/blender-*.png, from the installed extension"),
)}


def _atomic_write(path, data: bytes):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.chmod(tmp, 0o666 & ~umask)      # as an ordinary new file, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def make_picture(results_path, root=ROOT):
    """The README's picture from the main job's results: its first relit side-by-side PNG (truth |
    reconstruction | 4×difference, 16-bit) as an 8-bit PNG at ``PICTURE``. Returns its path."""
    import imagecodecs
    import numpy as np
    results_path = Path(results_path)
    row = _auto_row(json.loads(results_path.read_text()))
    if not row or not row.get("relight"):
        raise SystemExit(f"{results_path}: no relit row of the method auto chose, so no picture")
    source = results_path.parent / row["relight"][0]["png"]
    image = imagecodecs.png_decode(source.read_bytes())
    if image.dtype == np.uint16:
        image = np.round(image / 257.0).astype(np.uint8)
    data = imagecodecs.png_encode(image, level=9)
    if len(data) > PICTURE_MAX_BYTES:
        raise SystemExit(f"{source} makes a {len(data)} byte picture, more than {PICTURE_MAX_BYTES}")
    _atomic_write(Path(root) / PICTURE, data)
    return Path(root) / PICTURE


def collect(name, source=None, root=ROOT):
    """Copy a measurement's results file (``source``: the file or its folder; default where the
    measuring script writes it) byte for byte to docs/results/, and for ``demo`` make the picture."""
    m = MEASUREMENTS[name]
    source = Path(source) if source else Path(root) / m.results
    if source.is_dir():
        source = source / Path(m.results).name
    if not source.is_file():
        raise SystemExit(f"{name}: no results file {source}")
    json.loads(source.read_text())     # refuse a torn or non-JSON file before it replaces a good one
    target = Path(root) / RESULTS / m.target
    _atomic_write(target, source.read_bytes())
    print(f"{name}: {source} → {target.relative_to(root)}")
    if name == "demo":
        print(f"{name}: picture {make_picture(source, root).relative_to(root)}")
    return target


def measure(names, root=ROOT):
    """Run each measurement of ``names`` and collect its results; a measurement whose environment
    variable is unset is skipped with a message. Returns the names measured."""
    done = []
    for name in names:
        m = MEASUREMENTS[name]
        needs = (m.needs_env,) if isinstance(m.needs_env, str) else m.needs_env
        missing = [v for v in needs if v and not os.environ.get(v, "").strip()]
        if missing:
            print(f"{name}: skipped — {m.note or ', '.join(missing) + ' is not set'}; docs/results/{m.target} is kept",
                  flush=True)
            continue
        command = [sys.executable, *m.command]
        print(f"{name}: {' '.join(command)}  ({m.minutes})", flush=True)
        path = [str(root), *filter(None, [os.environ.get("PYTHONPATH")])]
        run = subprocess.run(command, cwd=root, env={**os.environ, "PYTHONPATH": os.pathsep.join(path)})
        if run.returncode != 0:
            raise SystemExit(f"{name}: {' '.join(command)} failed (exit status {run.returncode}); "
                             f"docs/results/{m.target} is kept")
        collect(name, root=root)
        done.append(name)
    return done


# --------------------------------------------------------------------------- formatting helpers
def _f(v, digits=2):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}"


def _pct(v):
    return "–" if v is None else f"{100 * v:.1f} %"


def _command(cmd):
    """A results file's command line without its --out folder (which only says where it was run)."""
    out, skip = [], False
    for part in cmd:
        if skip:
            skip = False
            continue
        if part == "--out":
            skip = True
            continue
        if part.startswith("--out="):
            continue
        out.append(part)
    return " ".join(out)


def _auto_row(data, case=None, geometry=None):
    rows = [r for r in data["rows"] if r.get("status") == "ok" and r.get("auto", "relight" in r)
            and (case is None or r["case"] == case) and (geometry is None or r["geometry"] == geometry)]
    return rows[0] if rows else None


def _auto_rows(data):
    return [r for r in data["rows"] if r.get("status") == "ok" and r.get("auto", "relight" in r)]


GEOMETRY_LABEL = {"rotate-and-rescan": "rotate", "three-light": "three-light", "two-lamp": "two-lamp",
                  "one-lamp": "one-lamp"}


def _psnrs(row, key):
    return ", ".join(_f(x["psnr"], 1) for x in row.get(key, [])) or "–"


def _lights(row, key="relight"):
    return ", ".join(f"{x['elevation']:g}°/{x['azimuth']:g}°" for x in row.get(key, []))


# --------------------------------------------------------------------------- renderers: Cycles
def render_picture(data, ctx):
    row = _auto_row(data)
    entry = row["relight"][0]
    rel = Path(os.path.relpath(PICTURE, Path(ctx.doc).parent)).as_posix()
    return (f"![The main job's print relit under a sun the scanner never used: true sheet | reconstruction "
            f"| 4×difference]({rel})\n\n"
            f"*The `{row['case']}` sheet rendered in Cycles, scanned by the simulated {row['geometry']} scanner, "
            f"reconstructed (`{row['method']}`) and built into a Blender material, relit beside the true sheet "
            f"under a sun at elevation {entry['elevation']:g}°, azimuth {entry['azimuth']:g}°: truth | "
            f"reconstruction | 4 × difference. PSNR {entry['psnr']:.1f} dB, ΔE2000 mean {entry['de_mean']:.2f}.*")


def _blender_picture(data, ctx, key, alt, caption):
    picture = data["pictures"][key]
    rel = Path(os.path.relpath(picture["path"], Path(ctx.doc).parent)).as_posix()
    s = data["seconds"]
    return (f"![{alt}]({rel})\n\n*{caption} Rendered headless from the installed extension in Blender "
            f"{data['blender']} by `render_scripts/blender_pictures.py`: scan {s['scan']:.0f} s, reconstruct "
            f"{s['reconstruct']:.0f} s (`{data['method']}`), relight preview {s['relight_preview']:.0f} s.*")


def render_blender_sheet_picture(data, ctx):
    mm = data["sheet_mm"]
    return _blender_picture(data, ctx, "sheet", "The built sheet on the default cube of Blender's startup scene",
                            f"The simulated print sheet ({mm[0]:.1f} × {mm[1]:.1f} mm) built at the 3D cursor on "
                            "the default cube of the startup scene, under its light, in Cycles.")


def render_blender_relight_picture(data, ctx):
    r = data["settings"]["relight"]
    return _blender_picture(data, ctx, "relight", "The Relight Preview of the built sheet",
                            f"Relight Preview of the same sheet: a sun of strength π at elevation "
                            f"{r['light_elevation']:g}°, azimuth {r['light_azimuth']:g}° and a black world, so "
                            "the still reads in the scan's pixel units.")


def render_main_job(data, ctx):
    row = _auto_row(data)
    lines = [f"`{_command(data['command'])}` ({data['elapsed_s']:.0f} s); method `auto` chose `{row['method']}`.", "",
             "| measured against the true sheet | value |", "|---|---|",
             f"| normal error mean / p95 / max | {_f(row['normal_mean'])}° / {_f(row['normal_p95'])}° / "
             f"{_f(row['normal_max'], 1)}° |",
             f"| albedo ΔE2000 mean / p95 | {_f(row['albedo_de_mean'])} / {_f(row['albedo_de_p95'])} |"]
    if "sigma_rel" in row:
        lines.append(f"| σ, k error of the worst material | {_pct(row['sigma_rel'])}, {_pct(row['k_rel'])} |")
    lines.append(f"| height RMSE | {_f(row['height_rmse_mm'], 4)} mm (relief {_f(row['height_range_mm'], 2)} mm) |")
    if row.get("relight"):
        lines += [f"| relit PSNR under {_lights(row)} (elevation/azimuth), normal-mapped plane | "
                  f"{_psnrs(row, 'relight')} dB |",
                  f"| … displaced by its height map | {_psnrs(row, 'relight_displaced')} dB |"]
    if row.get("relight_truth_plane"):
        lines.append(f"| the *true* maps through the same builds (what the comparison allows): plane; displaced | "
                     f"{_psnrs(row, 'relight_truth_plane')}; {_psnrs(row, 'relight_truth_displaced')} dB |")
    return "\n".join(lines)


def render_validate_table(data, ctx):
    rows = _auto_rows(data)
    first = rows[0] if rows else {}
    head = (f"`{_command(data['command'])}` — {len(rows)} sheet × geometry pairs, {data['elapsed_s']:.0f} s. "
            "Each row is the method `auto` chose. σ and k: the worst material of the sheet. Relit PSNR under "
            f"{_lights(first) or 'the novel suns'} (elevation/azimuth); relit ΔE2000: the worst of those lights.")
    lines = [head, "",
             "| case | geometry | auto | normal mean / p95 / max ° | albedo ΔE00 | σ rel | k rel | height RMSE mm "
             "| relit PSNR dB, plane | relit PSNR dB, displaced | relit ΔE00 mean / p95 (plane) "
             "| true maps: plane / displaced, min dB |",
             "|---|---|---|---|---:|---:|---:|---:|---|---|---|---|"]
    for r in rows:
        de = (f"{max(x['de_mean'] for x in r['relight']):.2f} / {max(x['de_p95'] for x in r['relight']):.2f}"
              if r.get("relight") else "–")
        ref = (f"{min(x['psnr'] for x in r['relight_truth_plane']):.1f} / "
               f"{min(x['psnr'] for x in r['relight_truth_displaced']):.1f}" if r.get("relight_truth_plane") else "–")
        lines.append(f"| {r['case']} | {GEOMETRY_LABEL.get(r['geometry'], r['geometry'])} | {r['method']} | "
                     f"{_f(r['normal_mean'])}/{_f(r['normal_p95'])}/{_f(r['normal_max'], 1)} | "
                     f"{_f(r['albedo_de_mean'])} | {_pct(r.get('sigma_rel'))} | {_pct(r.get('k_rel'))} | "
                     f"{_f(r['height_rmse_mm'], 4)} | {_psnrs(r, 'relight')} | {_psnrs(r, 'relight_displaced')} | "
                     f"{de} | {ref} |")
    return "\n".join(lines)


def render_validate_methods(data, ctx):
    """Mean normal error of every method on every sheet and geometry (not only auto's)."""
    methods = []
    for r in data["rows"]:
        if r["method"] not in methods:
            methods.append(r["method"])
    cells = {}
    order = []
    for r in data["rows"]:
        key = (r["case"], r["geometry"])
        if key not in cells:
            cells[key] = {}
            order.append(key)
        if r["status"] == "ok":
            text = f"{_f(r['normal_mean'])}" + (" (auto)" if r.get("auto", "relight" in r) else "")
        elif r["status"] == "duplicate":
            text = "= " + r["reason"].split("bit-identical to ")[-1].split("'")[0]
        else:
            text = "n/a: " + r["reason"].split(":")[0]
        cells[key][r["method"]] = text
    lines = ["Mean normal error (°) of every method. `= psn`: the method fell back to psn's estimator for that "
             "session (its maps are bit-identical to psn's); `n/a`: the method refused the session (the error "
             "it raised). On three-light and rotate-and-rescan sessions every method's normals then go through "
             "the joint refinement, which draws them together.", "",
             "| case | geometry | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for case, geometry in order:
        lines.append(f"| {case} | {GEOMETRY_LABEL.get(geometry, geometry)} | "
                     + " | ".join(cells[(case, geometry)].get(m, "") for m in methods) + " |")
    return "\n".join(lines)


def render_validate_targets(data, ctx):
    """Each target of the suite: how many rows meet it, and the worst row."""
    t = data["targets"]
    ok = [r for r in _auto_rows(data) if r["geometry"] != "one-lamp"]
    degrees, plain, dbs = (lambda v: f"{v:.2f}°"), (lambda v: f"{v:.2f}"), (lambda v: f"{v:.1f} dB")
    # (what, limit, higher is better, [(value, row)], format)
    checks = [
        ("normal mean, two-lamp and three-light", t["normal_mean_two_three"], False,
         [(r["normal_mean"], r) for r in ok if r["geometry"] in ("two-lamp", "three-light")], degrees),
        ("normal mean, rotate-and-rescan", t["normal_mean_rotate"], False,
         [(r["normal_mean"], r) for r in ok if r["geometry"] == "rotate-and-rescan"], degrees),
        ("albedo ΔE2000 mean", t["albedo_de"], False, [(r["albedo_de_mean"], r) for r in ok], plain),
        ("σ, worst material", t["gloss_rel"], False, [(r["sigma_rel"], r) for r in ok if "sigma_rel" in r], _pct),
        ("k, worst material", t["gloss_rel"], False, [(r["k_rel"], r) for r in ok if "k_rel" in r], _pct),
        ("relit PSNR under every novel light, plane", t["psnr"], True,
         [(min(x["psnr"] for x in r["relight"]), r) for r in ok if r.get("relight")], dbs),
        ("relit PSNR under every novel light, the true maps as a plane", t["psnr"], True,
         [(min(x["psnr"] for x in r["relight_truth_plane"]), r) for r in ok if r.get("relight_truth_plane")], dbs),
    ]
    lines = ["| target | limit | rows meeting it | worst (sheet, geometry) |", "|---|---|---:|---|"]
    for name, limit, higher, values, fmt in checks:
        if not values:
            continue
        worst_value, worst_row = (min if higher else max)(values, key=lambda vr: vr[0])
        met = sum(1 for v, _ in values if (v >= limit if higher else v <= limit))
        lines.append(f"| {name} | {'≥' if higher else '≤'} {fmt(limit)} | {met} of {len(values)} | "
                     f"{fmt(worst_value)} ({worst_row['case']}, "
                     f"{GEOMETRY_LABEL.get(worst_row['geometry'], worst_row['geometry'])}) |")
    return "\n".join(lines)


def render_validate_gonio(data, ctx):
    lines = ["| material | designed σ, k | measured σ, k (full model) | paper's line fit σ, k | effective albedo "
             "| lobe at 45° / 50° (outside the fit): rendered ÷ eq. 1 |", "|---|---|---|---|---|---|"]
    for g in data["gonio"]:
        check = " / ".join(_f(c["ratio"], 3) for c in g.get("check", []) if c.get("ratio")) or "–"
        lines.append(f"| {g['material']} | {_f(g['sigma_design'], 3)}, {_f(g['k_design'], 3)} | {_f(g['sigma'], 4)}, "
                     f"{_f(g['k'], 4)} | {_f(g['sigma_linear'], 4)}, {_f(g['k_linear'], 4)} | "
                     + ", ".join(_f(v, 3) for v in g["albedo_effective"]) + f" | {check} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- renderers: §5 study
def _study_constants():
    """The paper's Tables 1 and 2 and the method labels, from glossscan_core.study (one place for them)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from glossscan_core.study import PAPER_TABLE1, PAPER_TABLE2, SETUPS
    return PAPER_TABLE1, PAPER_TABLE2, {key: label for key, _, _, label, _ in SETUPS}


def render_study_table1(data, ctx):
    paper, _, labels = _study_constants()
    cfg, s = data["config"], data["summary"]
    bits = [f"{b}bit" for b in cfg["bit_depths"]]
    lines = [f"`glossscan simulate --seed {cfg['seed']}{' --quick' if cfg['quick'] else ''}`: "
             f"{cfg['size']}×{cfg['size']} px sheets at {cfg['dpi']:g} dpi, Gaussian bumps of amplitude "
             f"{cfg['amplitude_mm']} mm (variances {', '.join(f'{v:g}' for v in cfg['variances_mm2'])} mm², and "
             f"several bumps), σ {cfg['sigma']}, k {cfg['k']}; "
             f"{' and '.join(str(b) for b in cfg['bit_depths'])}-bit scans with noise.", "",
             "| method | paper mean / max ° | " + " | ".join(f"{b[:-3]} bit mean / max °" for b in bits)
             + " | target (first bit depth) |", "|---|---|" + "---|" * len(bits) + "---|"]
    for key, label in labels.items():
        p = paper.get(key)
        cells = []
        for b in bits:
            a = s.get(key, {}).get(b)
            cells.append("not available" if a is None else f"{a['mean_deg']:.2f} / {a['max_deg']:.2f}")
        entry = s.get(key, {})
        met = entry.get("meets_normal_target")
        target = (f"≤ {entry['target_mean_deg']:g} / {entry['target_max_deg']:g}: "
                  f"{'met' if met else 'not met'}" if "target_mean_deg" in entry else "–")
        lines.append(f"| {label} | {f'{p[0]} / {p[1]}' if p else '–'} | " + " | ".join(cells) + f" | {target} |")
    return "\n".join(lines)


def render_study_gloss(data, ctx):
    _, _, labels = _study_constants()
    s, cfg = data["summary"], data["config"]
    lines = [f"Worst relative error of σ or k over Figure 6 (the variance sweep, σ {cfg['sigma']}, k {cfg['k']}) "
             f"and Figure 7 (σ, then k, swept over {', '.join(f'{v:g}' for v in cfg['sweep'])}):", "",
             "| method | worst σ or k error |", "|---|---:|"]
    for key, label in labels.items():
        lines.append(f"| {label} | {_pct(s.get(key, {}).get('gloss_worst_rel_error'))} |")
    return "\n".join(lines)


def render_study_table2(data, ctx):
    _, paper, labels = _study_constants()
    t2 = data["table2"]
    gt = t2["truth_gonio_fit"]
    lines = [f"A synthetic gold sticker rendered with σ {t2['rendered']['sigma']}, k {t2['rendered']['k']}; its "
             "truth is fitted, as the paper did, to a flat patch lit from −40° to 40° in 5° steps.", "",
             "| method | σ | k | paper σ, k | normal error mean / max ° |", "|---|---:|---:|---|---|"]
    for key, label in labels.items():
        r = t2.get(key, {})
        p = paper.get(key)
        pp = f"{p[0]}, {p[1]}" if p else "–"
        if not r.get("available"):
            lines.append(f"| {label} | not available | | {pp} | |")
        elif "error" in r:
            lines.append(f"| {label} | error | | {pp} | {r['error'][:60]} |")
        else:
            lines.append(f"| {label} | {_f(r['sigma'], 3)} | {_f(r['k'], 3)} | {pp} | "
                         f"{r['mean_deg']:.2f} / {r['max_deg']:.1f} |")
    lines.append(f"| truth (−40…40° fit) | {gt['sigma']:.3f} | {gt['k']:.3f} | "
                 f"{paper['truth'][0]}, {paper['truth'][1]} | |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- renderers: benchmarks
def render_diligent(data, ctx):
    ref, target = data["reference_least_squares_8bit"], data["target_robust_16bit"]
    lines = ["| object | method | decode | mean ° | median ° | p95 ° | seconds | reference |",
             "|---|---|---|---:|---:|---:|---:|---|"]
    for r in data["rows"]:
        note = (f"widely quoted: {ref[r['object']]}°" if r["method"] == "least squares" and r["bits"] == 8 else
                f"target ≤ {target[r['object']]}°" if r["method"] == "robust" and r["bits"] == 16 else "")
        lines.append(f"| {r['object']} | {r['method']} | {r['bits']}-bit | {r['mean_deg']:.2f} | {r['median_deg']:.2f} "
                     f"| {r['p95_deg']:.2f} | {r['seconds']:.2f} | {note} |")
    return "\n".join(lines)


def render_peer(data, ctx):
    """Per object: every method on the same subsample, then GlossScan's on the whole mask."""
    rows = data["rows"]
    first = rows[0]
    source = (data.get("peer_source") or "").split(" at commit ")
    peer = f"RobustPhotometricStereo at commit {source[1].split()[0][:10]}" if len(source) == 2 else "RobustPhotometricStereo"
    lines = [f"{first['lights']} lights, 16-bit; {peer} (its single-process solvers) beside GlossScan on "
             f"{data['threads']} threads; the same {first['pixels']} pixels of each mask (seed {data['seed']}) for "
             "every method, then GlossScan's on the whole mask. Seconds: the solve alone, fastest of 3 for GlossScan."]
    for name in data["objects"]:
        mine = [r for r in rows if r["object"] == name]
        lines += ["", f"**{name}**", "", "| method | pixels | mean ° | seconds | kpx/s |", "|---|---:|---:|---:|---:|"]
        for r in mine:
            who = "peer" if r["implementation"] == "peer" else "GlossScan"
            where = ", whole mask" if r["sample"] == "mask" else ""
            lines.append(f"| {who} {r['method']}{where} | {r['pixels']} | {r['mean_deg']:.2f} | {r['seconds']:.3f} "
                         f"| {r['kpx_per_s']:.2f} |")
        by = {(r["implementation"], r["method"], r["sample"]): r for r in mine}
        l1, rob = by.get(("peer", "L1", "subsample")), by.get(("glossscan", "robust", "subsample"))
        whole = by.get(("glossscan", "robust", "mask"))
        if l1 and rob and whole:
            lines += ["", f"GlossScan robust against the peer's L1 on the same pixels: "
                          f"{rob['mean_deg'] - l1['mean_deg']:+.2f}°, {rob['kpx_per_s'] / l1['kpx_per_s']:.0f}× the "
                          f"pixels per second ({whole['kpx_per_s'] / l1['kpx_per_s']:.0f}× on the whole mask)."]
    return "\n".join(lines)


def _cell(text):
    """Text for a markdown table cell."""
    return text.replace("|", "\\|").replace("\n", " ")


def render_hostile(data, ctx):
    """The fuzzer's table per family, then each distinct crash with a case that shows it."""
    c = data["config"]
    t = data["total"]
    lines = [f"`{_command(data['command'])}` (seed {data['seed']}): {t['cases']} cases, each a `glossscan` child "
             f"process limited to "
             f"{c['memory_mb']} MiB of address space and {c['timeout_s']:g} s, {c['workers']} at a time "
             f"({data['elapsed_s']:.0f} s).", "",
             "| family | cases | ok | clean errors | crashes | data lost |", "|---|---:|---:|---:|---:|---:|"]
    for family, n in [*data["families"].items(), ("**all**", t)]:
        lines.append(f"| {family} | {n['cases']} | {n['ok']} | {n['clean_errors']} | {n['crashes']} | {n['data_lost']} |")
    if data["signatures"]:
        lines += ["", f"{len(data['signatures'])} distinct crashes:", "", "| crash | cases | for example |", "|---|---:|---|"]
        for sig in data["signatures"]:
            lines.append(f"| {_cell(sig['signature'])} | {sig['count']} | {sig['case']}: {_cell(sig['what'][:80])} |")
    if data["data_lost"]:
        lines += ["", "Data lost: " + "; ".join(f"{r['case']} (`{r['command']}`)" for r in data["data_lost"]) + "."]
    return "\n".join(lines)


SPEED_STAGE = {"sync": "sync (every map fsynced before the folder is published)", "write_exr": "write EXR",
               "write_previews": "write previews", "joint_refinement": "joint refinement",
               "bands": "bands: normals, refinement, σ and k, maps written"}
#: a sheet made in bands: the stages the sheet stage ran on its subsample, and the EXR files' closing
SPEED_STAGE_BANDED = {"normals": "sheet stage: normals", "regions": "sheet stage: regions",
                      "gloss": "sheet stage: gloss", "joint_refinement": "sheet stage: regions, σ, k, refinement",
                      "report": "sheet stage: report", "write_exr": "close the EXR files"}


def render_speed(data, ctx):
    runs = {r["joint_refinement"]: r for r in data["runs"]}
    plain, full = runs.get(False), runs.get(True)
    w, h = data["size_px"]
    floors = data.get("floors")
    lines = [f"{w} × {h} px ({data['megapixels']:.1f} Mpx, {data['dpi']:g} dpi), {plain['passes']} passes, "
             f"{data['cpu_count']} cores; `reconstruct` in a fresh process."]
    if floors:
        lines[0] += (f" Floors of this machine: copy {floors['copy_gb_s']:.1f} GB/s, the passes decoded in "
                     f"{floors['decode_s']:.2f} s, OpenEXR writing {floors['exr_gb_s']:.2f} GB/s uncompressed.")
    tiling = full.get("tiling") or {}
    names = {**SPEED_STAGE, **(SPEED_STAGE_BANDED if tiling.get("banded") else {})}
    if tiling.get("banded"):
        lines[0] += (f" Both runs make the maps in {tiling['bands']} band{'s' if tiling['bands'] != 1 else ''} after a sheet "
                     f"stage on one row and column in {tiling['sheet_stage_stride']} "
                     "([methods.md](methods.md#large-sheets-the-sheet-stage-and-bands-of-rows)).")
    lines += ["", "| stage | seconds, `--no-joint-refinement` | × floor | seconds, default | × floor |",
              "|---|---:|---:|---:|---:|"]

    def ratio(run, stage):
        floor, seconds = run.get("floors_s", {}).get(stage), run["timings_s"].get(stage)
        return f"{seconds / floor:.0f}×" if floor and seconds else "–"

    for s in (s for s in full["timings_s"] if s != "total"):
        a = "–" if s == "joint_refinement" else _f(plain["timings_s"].get(s))
        lines.append(f"| {names.get(s, s)} | {a} | {ratio(plain, s)} | {_f(full['timings_s'].get(s))} | "
                     f"{ratio(full, s)} |")
    pt, ft = plain["timings_s"]["total"], full["timings_s"]["total"]

    def total_ratio(run, total):
        floor = sum(run.get("floors_s", {}).values())
        return f"{total / floor:.0f}×" if floor else "–"

    lines += [f"| **total in process** | **{pt:.2f}** ({data['megapixels'] / pt:.1f} Mpx/s) | {total_ratio(plain, pt)} | "
              f"**{ft:.2f}** ({data['megapixels'] / ft:.1f} Mpx/s) | {total_ratio(full, ft)} |",
              f"| wall, with Python's start-up | {plain['wall_s']:.2f} | | {full['wall_s']:.2f} | |",
              f"| peak resident memory | {plain['peak_rss_gb']:.2f} GB | | {full['peak_rss_gb']:.2f} GB | |"]
    return "\n".join(lines)


def render_memory(data, ctx):
    joint = "with joint refinement (the default)" if data["joint_refinement"] else "`--no-joint-refinement`"
    lines = [f"`reconstruct --max-memory {data['max_memory']}`, {joint}, {data['cpu_count']} cores, 4 passes; "
             "a fresh process each.", "",
             "| sheet | px | Mpx | bands (rows of the first) | peak resident memory | wall |", "|---|---|---:|---|---:|---:|"]
    for r in data["runs"]:
        t = r["tiling"]
        lines.append(f"| {r['sheet']} | {r['size_px'][0]} × {r['size_px'][1]} | {r['megapixels']} | "
                     f"{t['bands']} ({t['first_band_rows']}) | {r['peak_rss_gib']:.2f} GiB | {r['wall_s']:.0f} s |")
    growth = data["growth"]
    lines += ["", f"Peak memory growth from the A4 sheet to the A3 sheet at twice the dpi ({_f(data['runs'][1]['megapixels'] / data['runs'][0]['megapixels'], 1)}× the pixels): "
              f"{100 * growth:+.1f} % — target ≤ +10 %: {'met' if growth <= 0.10 else 'NOT met'}."]
    agree, whole = data.get("agreement"), data.get("whole")
    if agree:
        lines += ["", f"The A4 maps in bands against the A4 sheet held whole (one stage: {whole['peak_rss_gib']:.2f} GiB, "
                  f"{whole['wall_s']:.0f} s), 8 rows each side of a band seam counted as at it:", "",
                  "| rows | normal mean ° | normal p99 ° | σ rel. median / mean | k rel. median / mean |",
                  "|---|---:|---:|---:|---:|"]
        for where, a in agree.items():
            lines.append(f"| {where} | {a['normal_mean_deg']:.4f} | {a['normal_p99_deg']:.3f} | "
                         f"{100 * a['sigma_rel_median']:.2f} / {100 * a['sigma_rel_mean']:.2f} % | "
                         f"{100 * a['k_rel_median']:.2f} / {100 * a['k_rel_mean']:.2f} % |")
    return "\n".join(lines)


def render_bands(data, ctx):
    lines = [f"{data['cpu_count']} cores; the sheet stage on every second row and column in both runs.", "",
             "| lights | method | px | bands (rows) | error held whole ° | error in bands ° | apart: mean ° | "
             "apart: p99 ° | σ apart: median | k apart: median | seams: Δ in bands / Δ held whole |",
             "|---|---|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in data["rows"]:
        a = r["agreement"]["away from seams"]
        lines.append(f"| {r['geometry']} | {r['method']} | {r['size_px'][0]} × {r['size_px'][1]} | "
                     f"{len(r['band_starts'])} ({r['band_rows']}) | {r['whole_error_deg']:.2f} | {r['banded_error_deg']:.2f} | "
                     f"{a['normal_mean_deg']:.2f} | {a['normal_p99_deg']:.1f} | {100 * a['sigma_rel_median']:.2f} % | "
                     f"{100 * a['k_rel_median']:.2f} % | {', '.join(_f(v) for v in r['seam_ratio'])} |")
    return "\n".join(lines)


def render_batch(data, ctx):
    w, h = data["size_px"]
    runs = data["runs"]
    lines = [f"`glossscan batch` of {runs[0]['sessions']} sessions of {w} × {h} px ({data['megapixels']:.1f} Mpx, "
             f"{data['dpi']:g} dpi, 4 passes) on a LocalCluster of {runs[0]['workers']} workers, "
             f"{data['cpu_count']} cores.", "",
             "| joint refinement | wall | sheets per hour | reconstruct per sheet |", "|---|---:|---:|---:|"]
    for r in runs:
        lines.append(f"| {'with (the default)' if r['joint_refinement'] else 'without'} | {r['wall_s']:.0f} s | "
                     f"{r['sheets_per_hour']:.1f} | {r['reconstruct_s_mean']:.0f} s |")
    return "\n".join(lines)


def render_colour(data, ctx):
    """The colour benchmark's three tables, as the script wrote them (its headings one level down)."""
    text = data["markdown"].strip().replace("\n### ", "\n#### ")
    return (f"`python benchmarks/colour.py --dpi {data['dpi']:g} --seed {data['seed']}` ({data['seconds']:.0f} s).\n\n"
            + ("#" + text if text.startswith("### ") else text))


def _share(v):
    return "–" if v is None or not math.isfinite(v) else f"{100 * v:.0f} %"


def _quantiles(q, fmt=_f):
    return " / ".join(fmt(v) for v in q)


def render_corpus(data, ctx):
    """Per geometry and half of the corpus: median / 90th percentile / worst of the per-sheet errors."""
    halves = {"check": "checking", "tune": "tuning"}
    lines = [f"{len({r['sheet'] for r in data['rows']})} sheets, {data['size']} px, {data['samples']} Cycles "
             "samples; each cell: median / 90th percentile / worst over the sheets of the per-sheet mean.", "",
             "| geometry | half | sheets | normal ° | normal °, uniform sheets | albedo ΔE00 | σ rel. (k ≥ 0.1) "
             "| k rel. (k ≥ 0.1) | uniform sheets split | relit PSNR below the true maps', dB |",
             "|---|---|---:|---|---|---|---|---|---|---|"]
    for s in sorted(data["summary"], key=lambda s: (s["split"] != "check", s["geometry"])):
        failed = f" ({s['errors']} failed)" if s["errors"] else ""
        lines.append(f"| {GEOMETRY_LABEL.get(s['geometry'], s['geometry'])} | {halves[s['split']]} | {s['sheets']}{failed} "
                     f"| {_quantiles(s['normal'])} | {_quantiles(s['normal_uniform'])} | {_quantiles(s['albedo_de'])} "
                     f"| {_quantiles(s['sigma_rel'], _share)} | {_quantiles(s['k_rel'], _share)} "
                     f"| {s['uniform_split']} of {s['uniform_sheets']} "
                     f"| {_quantiles(s['psnr_gap']) if 'psnr_gap' in s else '–'} |")
    return "\n".join(lines)


def render_corpus_targets(data, ctx):
    """The corpus's targets on its checking half, as render_scripts/corpus.py judged them."""
    return "\n".join(data["target_lines"])


def render_exact_material(data, ctx):
    """Per sheet: worst-light PSNR of the true maps and of the reconstruction through each material."""
    lines = [f"{len(data['rows'])} sheets, {data['size']} px, {data['samples']} Cycles samples, {data['geometry']} "
             "scans reconstructed with method auto; PSNR (dB) against the true sheet in the worst of "
             f"{len(data['rows'][0]['lights'])} novel suns.", "",
             "| sheet | steepest slope | true maps, exact | reconstruction, exact | true maps, Principled "
             "| reconstruction, Principled | true maps, exact, light bounces |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in data["rows"]:
        cells = [f"{min(r[key]):.1f}" for key in ("truth_exact", "reconstruction_exact", "truth_principled",
                                                  "reconstruction_principled", "truth_exact_bounced")]
        bound = " (σ at the fit's bound: not judged)" if r.get("sigma_at_bound") else ""
        lines.append(f"| {r['sheet']}{bound} | {r['max_slope_deg']:.1f}° | " + " | ".join(cells) + " |")
    return "\n".join(lines + [""] + data["target_lines"])


RENDERERS = {
    "exact-material": render_exact_material,
    "corpus": render_corpus,
    "corpus-targets": render_corpus_targets,
    "colour": render_colour,
    "relit-picture": render_picture,
    "blender-sheet-picture": render_blender_sheet_picture,
    "blender-relight-picture": render_blender_relight_picture,
    "main-job": render_main_job,
    "validate-suite": render_validate_table,
    "validate-methods": render_validate_methods,
    "validate-targets": render_validate_targets,
    "validate-gonio": render_validate_gonio,
    "study-table1": render_study_table1,
    "study-gloss": render_study_gloss,
    "study-table2": render_study_table2,
    "diligent": render_diligent,
    "peer": render_peer,
    "speed": render_speed,
    "memory": render_memory,
    "bands": render_bands,
    "batch": render_batch,
    "hostile": render_hostile,
}


# --------------------------------------------------------------------------- blocks
@dataclass
class Block:
    doc: Path            # relative to the root
    name: str
    source: str | None   # results file name under docs/results/
    start: int           # index of the opening marker line
    end: int             # index of the closing marker line
    body: list = field(default_factory=list)

    @property
    def where(self):
        return f"{self.doc}:{self.start + 1} figures:{self.name}"


def documents(root=ROOT):
    """README.md and docs/**/*.md (relative paths), in a stable order."""
    root = Path(root)
    docs = [Path("README.md")] if (root / "README.md").exists() else []
    docs += sorted(p.relative_to(root) for p in (root / "docs").rglob("*.md"))
    return docs


def parse(doc, lines):
    """(blocks, problems) of one document's lines (without newlines)."""
    blocks, problems, fenced, open_block = [], [], False, None
    for i, line in enumerate(lines):
        text = line.strip()
        if FENCE.match(text):
            fenced = not fenced
            continue
        if fenced:
            continue
        m = OPEN.match(text)
        if m:
            if open_block:
                problems.append(f"{open_block.where}: not closed before the next block at line {i + 1}")
            attrs = dict(ATTR.findall(m["attrs"]))
            open_block = Block(doc, m["name"], attrs.get("source"), i, -1)
            continue
        m = CLOSE.match(text)
        if m:
            if not open_block or m["name"] != open_block.name:
                problems.append(f"{doc}:{i + 1}: closing marker /figures:{m['name']} without its opening marker")
            else:
                open_block.end = i
                open_block.body = lines[open_block.start + 1:i]
                blocks.append(open_block)
            open_block = None
            continue
        if text.startswith("<!-- figures:") or text.startswith("<!-- /figures:"):
            problems.append(f"{doc}:{i + 1}: malformed figures marker {text!r} "
                            "(expected <!-- figures:NAME source=FILE.json --> on a line of its own)")
    if open_block:
        problems.append(f"{open_block.where}: no closing marker <!-- /figures:{open_block.name} -->")
    return blocks, problems


@dataclass
class Context:
    doc: Path
    source: str


def expected_body(block, root=ROOT, cache=None):
    """The lines a block should hold, or raise ValueError saying why it cannot be rendered."""
    if block.name not in RENDERERS:
        raise ValueError(f"unknown block name {block.name!r} (known: {', '.join(RENDERERS)})")
    if not block.source:
        raise ValueError("names no results file (source=FILE.json under docs/results/)")
    path = Path(root) / RESULTS / block.source
    if not path.is_file():
        raise ValueError(f"names the results file {RESULTS / block.source}, which is missing "
                         f"(make docs-figures, or tools/docs_figures.py collect)")
    cache = {} if cache is None else cache
    if path not in cache:
        try:
            cache[path] = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{RESULTS / block.source} is not valid JSON: {exc}") from None
    try:
        text = RENDERERS[block.name](cache[path], Context(block.doc, block.source))
    except (KeyError, TypeError, IndexError, AttributeError, ValueError) as exc:
        raise ValueError(f"cannot render from {RESULTS / block.source} "
                         f"(not the results of the measurement this block shows?): {type(exc).__name__}: {exc}") from None
    return ["", *text.rstrip("\n").split("\n"), ""]


def scan(root=ROOT):
    """{doc: (lines, [(block, expected body or None)], problems)} over every document."""
    out, cache = {}, {}
    for doc in documents(root):
        lines = (Path(root) / doc).read_text(encoding="utf-8").split("\n")
        blocks, problems = parse(doc, lines)
        rendered = []
        for b in blocks:
            try:
                rendered.append((b, expected_body(b, root, cache)))
            except ValueError as exc:
                problems.append(f"{b.where}: {exc}")
                rendered.append((b, None))
        out[doc] = (lines, rendered, problems)
    return out


def check(root=ROOT):
    """Problems (strings): each block that differs from what its results file says, or cannot be rendered."""
    problems = []
    for doc, (lines, rendered, doc_problems) in scan(root).items():
        problems += doc_problems
        for b, body in rendered:
            if body is not None and body != b.body:
                problems.append(f"{b.where}: differs from what docs/results/{b.source} says "
                                "(run python tools/docs_figures.py render)")
    return problems


def render(root=ROOT):
    """Rewrite every block from its results file. Nothing is written unless every block renders;
    each changed document is replaced atomically. Returns (changed documents, problems)."""
    scanned = scan(root)
    problems = [p for _, (_, _, ps) in scanned.items() for p in ps]
    if problems:
        return [], problems
    new_texts = {}
    for doc, (lines, rendered, _) in scanned.items():
        new = list(lines)
        for b, body in sorted(rendered, key=lambda item: -item[0].start):   # bottom up: indices stay valid
            new[b.start + 1:b.end] = body
        if new != lines:
            new_texts[doc] = "\n".join(new)
    for doc, text in new_texts.items():
        _atomic_write(Path(root) / doc, text.encode("utf-8"))
    return sorted(new_texts), []


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="measurements: " + "; ".join(
                                         f"{m.name}: {m.minutes}" + (f" ({m.note})" if m.note else "")
                                         for m in MEASUREMENTS.values()))
    parser.add_argument("command", nargs="?", default="render", choices=("render", "check", "measure", "collect"))
    parser.add_argument("name", nargs="?", help="collect: the measurement (" + ", ".join(MEASUREMENTS) + ")")
    parser.add_argument("--check", action="store_true", help="same as the command check")
    parser.add_argument("--only", help="measure: comma-separated measurements (default: all)")
    parser.add_argument("--from", dest="source", help="collect: the results file (or its folder)")
    parser.add_argument("--root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    command = "check" if args.check else args.command
    if command == "check":
        problems = check(args.root)
        for p in problems:
            print(p)
        if problems:
            print(f"{len(problems)} figures block(s) out of date or broken", file=sys.stderr)
            return 1
        print("every figures block matches docs/results/")
        return 0
    if command == "render":
        changed, problems = render(args.root)
        for p in problems:
            print(p, file=sys.stderr)
        if problems:
            print("nothing written", file=sys.stderr)
            return 1
        print("rewrote " + ", ".join(map(str, changed)) if changed else "every figures block was up to date")
        return 0
    if command == "collect":
        if args.name not in MEASUREMENTS:
            parser.error(f"collect needs a measurement name: {', '.join(MEASUREMENTS)}")
        collect(args.name, args.source, args.root)
        return 0
    names = [n for n in (args.only or ",".join(MEASUREMENTS)).split(",") if n]
    unknown = [n for n in names if n not in MEASUREMENTS]
    if unknown:
        parser.error(f"unknown measurement {', '.join(unknown)}; choose from {', '.join(MEASUREMENTS)}")
    measure(names, args.root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
