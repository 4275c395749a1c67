"""Throughput of `glossscan batch`: sheets per hour on a LocalCluster of this machine.

Default: 4 sessions of an A4 sheet at 600 dpi (4960 × 7016 px) scanned in 4 passes (three point
lights and the reflector, 16-bit TIFF), simulated once by ``benchmarks/speed.py``'s code into the
same cache folder (``out/bench-a4/session-WxH``, shared with ``make bench-speed``). The sessions
of the batch are that one session's files hard-linked (copied where links cannot be made) into
``--sessions`` folders, so they cost no simulation and no disk. Each configuration reconstructs
every sheet into a fresh maps folder (nothing skipped) on one LocalCluster of ``--workers``
processes, without and with joint refinement, and prints a table: sessions, workers, wall
seconds (the batch, the cluster started beforehand), sheets per hour.

    python benchmarks/batch.py [--size 4960x7016] [--sessions 4] [--workers N] [--cache out/bench-a4]
                               [--joint both|with|without] [--json PATH]
"""
import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.speed import simulate  # noqa: E402


def size(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError("give the sheet size as WIDTHxHEIGHT pixels, e.g. 4960x7016") from None
    if min(width, height) < 8:
        raise argparse.ArgumentTypeError("a sheet is at least 8 × 8 px")
    return width, height


def cached_session(cache: Path, width: int, height: int, dpi: float) -> Path:
    """The simulated session of ``benchmarks/speed.py`` (4 passes, 16-bit TIFF) in ``cache``, made once."""
    session = cache / f"session-{width}x{height}"
    if not (session / "session.json").exists():
        print(f"simulating a {width}×{height} px session into {session} …", flush=True)
        print(f"  simulated in {simulate(session, width, height, dpi):.1f} s", flush=True)
    return session


def sessions_folder(session: Path, folder: Path, count: int) -> Path:
    """``folder`` holding ``count`` session folders sheet-NN, each the files of ``session`` hard-linked."""
    for i in range(count):
        sheet = folder / f"sheet-{i:03d}"
        if (sheet / "session.json").exists():
            continue
        tmp = folder / f".sheet-{i:03d}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for f in session.iterdir():
            if f.is_file():
                try:
                    os.link(f, tmp / f.name)
                except OSError:
                    shutil.copy2(f, tmp / f.name)
        tmp.rename(sheet)
    return folder


def main():
    from glossscan_core.batch import batch_client, cores, run_batch
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=size, default=(4960, 7016), metavar="WxH", help="sheet size, px (default A4 at 600 dpi)")
    parser.add_argument("--sessions", type=int, default=4, metavar="N", help="sessions in the batch (default 4)")
    parser.add_argument("--workers", type=int, default=cores(), help="worker processes (default: one per core)")
    parser.add_argument("--dpi", type=float, default=600.0)
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "bench-a4")
    parser.add_argument("--joint", choices=("both", "with", "without"), default="both",
                        help="with joint refinement (the default of reconstruct), without it, or both")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the runs as JSON to PATH (atomically)")
    args = parser.parse_args()
    width, height = args.size
    session = cached_session(args.cache, width, height, args.dpi)
    sessions = sessions_folder(session, args.cache / f"batch-{width}x{height}", args.sessions)
    joints = {"both": (False, True), "with": (True,), "without": (False,)}[args.joint]
    runs = []
    t = time.perf_counter()
    with batch_client(workers=args.workers, dashboard_address=":0") as client:
        started = time.perf_counter() - t
        for joint in joints:
            with tempfile.TemporaryDirectory(dir=args.cache) as tmp:
                t = time.perf_counter()
                report = run_batch(sessions, Path(tmp) / "maps", client=client, joint_refinement=joint)
                wall = time.perf_counter() - t
            totals = report["totals"]
            if totals["done"] != args.sessions:
                sys.exit(f"batch.py: only {totals['done']} of {args.sessions} sheets were done: "
                         + "; ".join(f"{r['sheet']}: {r['error']}" for r in report["sheets"] if r["error"]))
            runs.append({"joint_refinement": joint, "sessions": args.sessions, "workers": args.workers,
                         "wall_s": round(wall, 3), "sheets_per_hour": round(args.sessions / wall * 3600, 2),
                         "reconstruct_s_mean": round(report["reconstruct_s"] / args.sessions, 3)})
    mpx = width * height / 1e6
    print(f"\nglossscan batch of {args.sessions} sessions of {width}×{height} px ({mpx:.1f} Mpx, 4 passes) on a "
          f"LocalCluster of {args.workers} worker(s), {os.cpu_count()} cores (cluster started in {started:.1f} s)\n")
    print("| joint refinement | sessions | workers | wall s | sheets per hour | reconstruct s per sheet |")
    print("|---|---:|---:|---:|---:|---:|")
    for run in runs:
        print(f"| {'with' if run['joint_refinement'] else 'without'} | {run['sessions']} | {run['workers']} | "
              f"{run['wall_s']:.1f} | {run['sheets_per_hour']:.1f} | {run['reconstruct_s_mean']:.1f} |")
    if args.json is not None:
        from glossscan_core.imageio import atomic_write_text
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps({
            "benchmark": "batch", "size_px": [width, height], "dpi": args.dpi, "megapixels": mpx,
            "cpu_count": os.cpu_count(), "cluster_start_s": round(started, 3), "runs": runs,
            "command": ["python", "benchmarks/batch.py", *sys.argv[1:]]}, indent=1) + "\n")


if __name__ == "__main__":
    main()
