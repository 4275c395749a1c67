"""Speed and memory of `glossscan reconstruct` on a large synthetic session.

Default: an A4 sheet at 600 dpi (4960 × 7016 px) scanned in 4 passes (three point lights and
the reflector, 16-bit TIFF). The session is simulated once into a cache folder, then
reconstruct runs in a fresh process whose peak resident memory is read from the kernel.
Runs it twice, without joint refinement (the stages before joint refinement) and with it (the default), and
prints for each a table of seconds and Mpx/s per stage, the wall time and the peak memory.

Beside each stage it prints the stage's floor on this machine and its ratio to it: the time to
decode the passes it must read once (16-bit TIFF into float32, files in the page cache) plus the
time to move the maps it must read and write at this machine's copy bandwidth (``numpy.copyto``
of 1 GiB), and for the EXR stage the time OpenEXR takes to write the same number of bytes
uncompressed. Rounds, windows and restarts are the stage's own: they are what the ratio shows.

Then, where the DiLiGenT data and the peer's RobustPhotometricStereo code are named (``--diligent``
or $GLOSSSCAN_DILIGENT, ``--peer`` or $GLOSSSCAN_PEER_RPS), it runs the side-by-side photometric
stereo benchmark of ``benchmarks/peer.py`` on the same machine (``--no-peer`` skips it).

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

from benchmarks.peer import DATA_VARIABLE, PEER_VARIABLE, BenchmarkError, data_root, peer_root  # noqa: E402
from benchmarks.peer import run as run_peer  # noqa: E402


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
    parser.add_argument("--diligent", type=Path, default=data_root(),
                        help=f"the DiLiGenT folder for the peer comparison (default ${DATA_VARIABLE})")
    parser.add_argument("--peer", type=Path, default=peer_root(),
                        help=f"the peer's RobustPhotometricStereo folder (default ${PEER_VARIABLE})")
    parser.add_argument("--no-peer", action="store_true", help="skip the side-by-side photometric stereo benchmark")
    args = parser.parse_args()
    session = Path(args.cache) / f"session-{args.width}x{args.height}"
    if not (session / "session.json").exists():
        print(f"simulating {args.width}×{args.height} px session into {session} …", flush=True)
        print(f"  simulated in {simulate(session, args.width, args.height, args.dpi):.1f} s", flush=True)
    mpx = args.width * args.height / 1e6
    reports = [run(session, args.cache, joint) for joint in (False, True)]
    # measured after the runs: the parent's memory at a fork counts in the child's peak (ru_maxrss)
    floors = measure_floors(session, args.cache, args.width, args.height)
    print(f"this machine's floors: copy bandwidth {floors['copy_gb_s']:.1f} GB/s; decoding the passes "
          f"{floors['decode_s']:.2f} s; OpenEXR writes {floors['exr_gb_s']:.2f} GB/s uncompressed")
    runs = []
    for joint, (report, wall, peak_gb) in zip((False, True), reports):
        runs.append({"joint_refinement": joint, "timings_s": report["timings_s"], "wall_s": round(wall, 3),
                     "peak_rss_gb": round(peak_gb, 3), "passes": len(report["clipped_pixels"]),
                     "method": report["method"], "tiling": report.get("tiling")})
        title = ("the stages before joint refinement: albedo, normals, gloss fit, height, EXR writing (--no-joint-refinement)"
                 if not joint else "the default, with joint refinement")
        print(f"\nreconstruct of {args.width}×{args.height} px ({mpx:.1f} Mpx), "
              f"{len(report['clipped_pixels'])} passes, on {os.cpu_count()} cores — {title}\n")
        stage_floors = {stage: floor for stage, floor in floors_of_stages(floors, args.width * args.height,
                                                                          report["files"],
                                                                          tiling=report.get("tiling")).items()
                        if report["timings_s"].get(stage, 0) > 0}
        runs[-1]["floors_s"] = {k: round(v, 3) for k, v in stage_floors.items()}
        print("| stage | seconds | Mpx/s | floor (s) | × floor |\n|---|---:|---:|---:|---:|")
        for stage, seconds in report["timings_s"].items():
            if stage != "total" and seconds > 0:
                floor = stage_floors.get(stage)
                ratio = f"{seconds / floor:.0f}×" if floor else "—"
                print(f"| {stage} | {seconds:.2f} | {mpx / max(seconds, 1e-9):.1f} | "
                      f"{'—' if floor is None else f'{floor:.3f}'} | {ratio} |")
        total, floor = report["timings_s"]["total"], sum(stage_floors.values())
        print(f"| **total (in process)** | **{total:.2f}** | {mpx / total:.1f} | {floor:.2f} | {total / floor:.0f}× |")
        print(f"| **wall incl. start-up** | **{wall:.2f}** | | | |")
        print(f"\npeak resident memory: {peak_gb:.2f} GB")
    if args.json is not None:
        from glossscan_core.imageio import atomic_write_text
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps({
            "benchmark": "speed", "size_px": [args.width, args.height], "dpi": args.dpi, "megapixels": mpx,
            "cpu_count": os.cpu_count(), "threads": os.environ.get("GLOSSSCAN_THREADS"), "floors": floors,
            "runs": runs,
            "command": ["python", "benchmarks/speed.py", *sys.argv[1:]]}, indent=1) + "\n")
    if args.no_peer:
        return
    if args.diligent is None or args.peer is None:
        print(f"\nthe peer comparison needs --diligent (or ${DATA_VARIABLE}) and --peer (or ${PEER_VARIABLE}): skipped")
        return
    print("\nphotometric stereo beside the peer's RobustPhotometricStereo on DiLiGenT (benchmarks/peer.py)\n")
    try:
        run_peer(args.diligent, args.peer)
    except BenchmarkError as exc:
        sys.exit(f"speed.py: {exc}")


def measure_floors(session, cache, width, height):
    """This machine's floors: copy bandwidth (GB/s, best of 3 of ``numpy.copyto`` over 1 GiB), the time
    to decode every pass of ``session`` into float32 (s, best of 2: files in the page cache), and
    OpenEXR's uncompressed write rate (GB/s) for one float32 RGB map of the sheet's size."""
    import numpy as np
    import tifffile
    from glossscan_core.imageio import write_exr
    a = np.ones(2**28, np.float32)
    b = np.empty_like(a)
    copy = min(_timed(lambda: np.copyto(b, a)) for _ in range(3))
    del a, b
    passes = sorted(Path(session).glob("pass_*.tif"))
    decode = min(sum(_timed(lambda p=p: tifffile.imread(p).astype(np.float32) * np.float32(1 / 65535))
                     for p in passes) for _ in range(2))
    rgb = np.random.default_rng(0).random((height, width, 3), dtype=np.float32)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        exr = _timed(lambda: write_exr(Path(tmp) / "floor.exr", rgb, compression="none", durable=False))
    # copyto reads and writes: 2 × 1 GiB moved
    return {"copy_gb_s": 2 * 2**30 / copy / 1e9, "decode_s": decode, "exr_gb_s": rgb.nbytes / exr / 1e9}


def floors_of_stages(floors, pixels, files, channels=3, tiling=None):
    """Seconds per stage at the floors of :func:`measure_floors`: what the stage must read and write once.

    normals: decode the passes, write normal and albedo; regions: read the albedo, write labels;
    gloss: decode the passes, read normal and albedo, write σ, k; joint refinement: decode the
    passes, read and write normal and albedo; report: read the albedo and labels; height: read the
    normal, write the height; write_exr:
    the bytes of the EXR files written (``files``, stored as :data:`glossscan_core.maps.MAP_FILES`
    says) at OpenEXR's uncompressed rate; write_previews: read the maps once. A sheet made in bands
    (report.json → ``tiling``): the stages before the bands ran on the sheet stage's subsample
    (1 / stride² of the pixels), and the bands decode the passes, write every map but the height and
    write the EXR files (whose closing is then all that ``write_exr`` times).
    """
    from glossscan_core.maps import MAP_FILES
    move = 4 * pixels / (floors["copy_gb_s"] * 1e9)           # seconds per float32 value per pixel moved
    written = {m.file: m for m in MAP_FILES.values()}
    exr_bytes = sum(pixels * (m.channels or channels) * (2 if m.half else 4) for f, m in written.items() if f in files)
    out = {"normals": floors["decode_s"] + move * (3 + channels),
           "regions": move * (channels + 0.25),
           "gloss": floors["decode_s"] + move * (3 + channels + 2),
           "joint_refinement": floors["decode_s"] + move * 2 * (3 + channels),
           "report": move * (channels + 0.25),
           "height": move * (3 + 1),
           "write_exr": exr_bytes / (floors["exr_gb_s"] * 1e9),
           "write_previews": move * (3 + channels + 3)}
    if tiling and tiling.get("banded"):
        share = 1.0 / tiling["sheet_stage_stride"] ** 2
        for stage in ("normals", "regions", "gloss", "joint_refinement", "report"):
            out[stage] *= share
        out["bands"] = floors["decode_s"] + move * (3 + channels + 3) + out.pop("write_exr")
    return out


def _timed(function):
    t = time.perf_counter()
    function()
    return time.perf_counter() - t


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
