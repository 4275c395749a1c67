"""Speed and memory of `glossscan reconstruct` on a large synthetic session.

Default: an A4 sheet at 600 dpi (4960 × 7016 px) scanned in 4 passes (three point lights and
the reflector, 16-bit TIFF). The session is simulated once into a cache folder, then
reconstruct runs in a fresh process whose peak resident memory is read from the kernel.
Runs it twice, without joint refinement (the stages before joint refinement) and with it (the default), and
prints for each a table of seconds and Mpx/s per stage, the wall time and the peak memory.

    python benchmarks/speed.py [--width 4960 --height 7016] [--cache out/bench-a4] [--json PATH]

``--json PATH`` also writes both runs as JSON (what ``tools/docs_figures.py`` renders into the docs).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def simulate(folder, width, height, dpi):
    from glossscan_core.synthetic import synthetic_sheet, write_synthetic_session
    t = time.perf_counter()
    sheet = synthetic_sheet("print", (height, width), dpi, seed=0)
    write_synthetic_session(sheet, folder, "three-light", 16, file_format="tiff", truth=False)
    return time.perf_counter() - t


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=4960)
    parser.add_argument("--height", type=int, default=7016)
    parser.add_argument("--dpi", type=float, default=600.0)
    parser.add_argument("--cache", default=str(ROOT / "out" / "bench-a4"))
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write both runs as JSON to PATH (atomically)")
    args = parser.parse_args()
    session = Path(args.cache) / f"session-{args.width}x{args.height}"
    if not (session / "session.json").exists():
        print(f"simulating {args.width}×{args.height} px session into {session} …", flush=True)
        print(f"  simulated in {simulate(session, args.width, args.height, args.dpi):.1f} s", flush=True)
    mpx = args.width * args.height / 1e6
    runs = []
    for joint in (False, True):
        report, wall, peak_gb = run(session, args.cache, joint)
        runs.append({"joint_refinement": joint, "timings_s": report["timings_s"], "wall_s": round(wall, 3),
                     "peak_rss_gb": round(peak_gb, 3), "passes": len(report["clipped_pixels"]),
                     "method": report["method"]})
        title = ("the stages before joint refinement: albedo, normals, gloss fit, height, EXR writing (--no-joint-refinement)"
                 if not joint else "the default, with joint refinement")
        print(f"\nreconstruct of {args.width}×{args.height} px ({mpx:.1f} Mpx), "
              f"{len(report['clipped_pixels'])} passes, on {os.cpu_count()} cores — {title}\n")
        print("| stage | seconds | Mpx/s |\n|---|---:|---:|")
        for stage, seconds in report["timings_s"].items():
            if stage != "total" and (joint or stage != "joint_refinement"):
                print(f"| {stage} | {seconds:.2f} | {mpx / max(seconds, 1e-9):.1f} |")
        total = report["timings_s"]["total"]
        print(f"| **total (in process)** | **{total:.2f}** | {mpx / total:.1f} |")
        print(f"| **wall incl. start-up** | **{wall:.2f}** | |")
        print(f"\npeak resident memory: {peak_gb:.2f} GB")
    if args.json is not None:
        from glossscan_core.imageio import atomic_write_text
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps({
            "benchmark": "speed", "size_px": [args.width, args.height], "dpi": args.dpi, "megapixels": mpx,
            "cpu_count": os.cpu_count(), "threads": os.environ.get("GLOSSSCAN_THREADS"), "runs": runs,
            "command": ["python", "benchmarks/speed.py", *sys.argv[1:]]}, indent=1) + "\n")


def run(session, cache, joint):
    """reconstruct in a fresh process: (report, wall seconds, peak resident GB of that process)."""
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        out = Path(tmp) / "maps"
        code = ("import resource; from glossscan_core.reconstruct import reconstruct; "
                f"reconstruct({str(session)!r}, {str(out)!r}, joint_refinement={joint}); "
                "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
        t = time.perf_counter()
        done = subprocess.run([sys.executable, "-W", "ignore", "-c", code], check=True, cwd=ROOT,
                              env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
        wall = time.perf_counter() - t
        report = json.loads((out / "report.json").read_text())
    return report, wall, int(done.stdout.split()[-1]) / 1024**2

if __name__ == "__main__":
    main()
