"""Peak memory of `glossscan reconstruct` as the sheet grows: an A4 sheet at 600 dpi against an A3
sheet at 1200 dpi (simulated sessions, 4 passes: three point lights and the reflector, 16-bit TIFF).

The A4 session is the one ``benchmarks/speed.py`` simulates (into the same cache). The A3 session
at 1200 dpi (11693 × 19843 px, 232 Mpx, 5.6 GB of passes) is made from it without holding it: each
pass is the A4 pass mirrored into tiles up to the A3 size, written band by band into a TIFF. Each
reconstruct runs in a fresh process under the same ``--max-memory``; the table gives its peak
resident memory (``ru_maxrss``), the bands it used and its time, and the growth from A4 to A3.
The A4 sheet is then reconstructed once more held whole (one stage, no bands), and its maps are
compared with the banded ones, away from the band seams and at them.

    python benchmarks/memory.py [--max-memory 2G] [--cache out/bench-a4] [--no-joint-refinement] [--json PATH]
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.speed import simulate  # noqa: E402

A4 = (4960, 7016, 600.0)
A3 = (11693, 19843, 1200.0)
#: rows of the A3 passes made and written at a time
WRITE_ROWS = 1024


def a4_session(cache):
    width, height, dpi = A4
    session = Path(cache) / f"session-{width}x{height}"
    if not (session / "session.json").exists():
        print(f"simulating the A4 session into {session} …", flush=True)
        print(f"  simulated in {simulate(session, width, height, dpi):.1f} s", flush=True)
    return session


def mirrored(length, source):
    """Indices 0 … length − 1 into an axis of ``source`` pixels, mirrored back and forth (no seams)."""
    period = np.r_[np.arange(source), np.arange(source - 1, -1, -1)]
    return period[np.arange(length) % period.size]


def a3_session(cache, a4):
    """The A3 session at 1200 dpi made from the A4 passes (mirror-tiled), once, into the cache."""
    import tifffile
    width, height, dpi = A3
    session = Path(cache) / f"session-{width}x{height}"
    if (session / "session.json").exists():
        return session
    print(f"making the A3 session at 1200 dpi into {session} …", flush=True)
    t = time.perf_counter()
    staging = session.with_name(session.name + ".partial")
    staging.mkdir(parents=True, exist_ok=True)
    document = json.loads((a4 / "session.json").read_text())
    cols = None
    for entry in document["passes"]:
        source = tifffile.memmap(a4 / entry["file"])
        rows = mirrored(height, source.shape[0])
        cols = mirrored(width, source.shape[1]) if cols is None else cols
        # tifffile streams the strips as the generator yields them: one band held at a time
        bands = (np.ascontiguousarray(source[rows[a:a + WRITE_ROWS]][:, cols]) for a in range(0, height, WRITE_ROWS))
        tifffile.imwrite(staging / entry["file"], data=bands, shape=(height, width, source.shape[2]),
                         dtype=source.dtype, photometric="rgb", rowsperstrip=WRITE_ROWS)
        del source
    document["dpi"] = dpi
    (staging / "session.json").write_text(json.dumps(document, indent=2) + "\n")
    staging.rename(session)
    print(f"  made in {time.perf_counter() - t:.1f} s", flush=True)
    return session


def run(session, out, max_memory, joint, whole=False):
    """reconstruct into ``out`` in a fresh process: (report, wall seconds, peak resident GiB of that
    process). ``whole``: the sheet held whole, in one stage (no sheet stage on a subsample, no bands)."""
    options = f"joint_refinement={joint}, " + ("sheet_pixels=10**12" if whole else
                                               f"max_memory=parse_memory({max_memory!r})")
    code = ("import resource; from glossscan_core.reconstruct import reconstruct; "
            "from glossscan_core.reconstruct.tiles import parse_memory; "
            f"reconstruct({str(session)!r}, {str(out)!r}, {options}); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-W", "ignore", "-c", code], cwd=ROOT, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True)
    if done.returncode:
        sys.exit(f"memory.py: reconstruct of {session} failed:\n{done.stderr[-3000:]}")
    wall = time.perf_counter() - t
    report = json.loads((Path(out) / "report.json").read_text())
    return report, wall, int(done.stdout.split()[-1]) / 1024**2


def agreement(banded, whole, band_starts):
    """How the banded maps of a sheet differ from its maps made whole: normal angle (°) mean and
    99th percentile; σ and k relative difference, median and mean, away from the band seams
    (8 rows each side left out) and at them."""
    from glossscan_core.geometry import angular_error_deg
    from glossscan_core.maps import read_map
    out = {}
    a, b = read_map(banded, "normal"), read_map(whole, "normal")
    h = a.shape[0]
    seam = np.zeros(h, bool)
    for edge in band_starts[1:]:
        seam[max(0, edge - 8):edge + 8] = True
    rows = {"away from seams": ~seam, "at seams": seam}
    for where, pick in rows.items():
        e = np.concatenate([angular_error_deg(a[r].reshape(-1, 3), b[r].reshape(-1, 3))
                            for r in np.array_split(np.flatnonzero(pick), max(1, pick.sum() // 256))])
        out[where] = {"normal_mean_deg": round(float(e.mean()), 4), "normal_p99_deg": round(float(np.percentile(e, 99)), 4)}
    del a, b
    for key in ("sigma", "k"):
        x, y = read_map(banded, key), read_map(whole, key)
        rel = np.abs(x - y) / np.maximum(np.abs(y), 1e-3)
        for where, pick in rows.items():
            out[where][f"{key}_rel_median"] = round(float(np.median(rel[pick])), 5)
            out[where][f"{key}_rel_mean"] = round(float(rel[pick].mean()), 5)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-memory", default="2G", help="the --max-memory of every run (default 2G: less than the A4 sheet takes held whole, so that it binds both sheets)")
    parser.add_argument("--cache", default=str(ROOT / "out" / "bench-a4"))
    parser.add_argument("--no-joint-refinement", action="store_true", help="time the runs without joint refinement")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the runs as JSON to PATH (atomically)")
    args = parser.parse_args()
    a4 = a4_session(args.cache)
    a3 = a3_session(args.cache, a4)
    joint = not args.no_joint_refinement
    rows = []
    with tempfile.TemporaryDirectory(dir=args.cache) as tmp:
        for name, session, (width, height, dpi) in (("A4, 600 dpi", a4, A4), ("A3, 1200 dpi", a3, A3)):
            print(f"reconstruct of the {name} session ({width} × {height} px) …", flush=True)
            report, wall, peak = run(session, Path(tmp) / name[:2], args.max_memory, joint)
            rows.append({"sheet": name, "size_px": [width, height], "megapixels": round(width * height / 1e6, 1),
                         "peak_rss_gib": round(peak, 3), "wall_s": round(wall, 1), "tiling": report["tiling"],
                         "timings_s": report["timings_s"], "method": report["method"]})
            if name.startswith("A3"):
                shutil.rmtree(Path(tmp) / name[:2])
        print("reconstruct of the A4 session held whole, to compare …", flush=True)
        _, whole_wall, whole_peak = run(a4, Path(tmp) / "A4-whole", None, joint, whole=True)
        agree = agreement(Path(tmp) / "A4", Path(tmp) / "A4-whole", rows[0]["tiling"]["band_starts"])
    growth = rows[1]["peak_rss_gib"] / rows[0]["peak_rss_gib"] - 1.0
    print(f"\n`--max-memory {args.max_memory}`, joint refinement {'on' if joint else 'off'}, {os.cpu_count()} cores\n")
    print("| sheet | px | Mpx | bands (first, rows) | peak resident memory | wall |\n|---|---|---:|---|---:|---:|")
    for r in rows:
        t = r["tiling"]
        print(f"| {r['sheet']} | {r['size_px'][0]} × {r['size_px'][1]} | {r['megapixels']} | "
              f"{t['bands']} ({t['first_band_rows']}) | {r['peak_rss_gib']:.2f} GiB | {r['wall_s']:.0f} s |")
    print(f"\npeak memory growth from A4 at 600 dpi to A3 at 1200 dpi: {100 * growth:+.1f} % (target ≤ +10 %)")
    print(f"\nthe A4 maps in bands against the A4 sheet held whole ({whole_peak:.2f} GiB, {whole_wall:.0f} s):\n")
    print("| rows | normal mean ° | normal p99 ° | σ rel. median / mean | k rel. median / mean |\n|---|---:|---:|---:|---:|")
    for where, a in agree.items():
        print(f"| {where} | {a['normal_mean_deg']:.4f} | {a['normal_p99_deg']:.3f} | "
              f"{100 * a['sigma_rel_median']:.2f} / {100 * a['sigma_rel_mean']:.2f} % | "
              f"{100 * a['k_rel_median']:.2f} / {100 * a['k_rel_mean']:.2f} % |")
    if args.json is not None:
        from glossscan_core.imageio import atomic_write_text
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps({
            "benchmark": "memory", "max_memory": args.max_memory, "joint_refinement": joint,
            "cpu_count": os.cpu_count(), "runs": rows, "growth": round(growth, 4),
            "whole": {"peak_rss_gib": round(whole_peak, 3), "wall_s": round(whole_wall, 1)}, "agreement": agree,
            "command": ["python", "benchmarks/memory.py", *sys.argv[1:]]}, indent=1) + "\n")


if __name__ == "__main__":
    main()
