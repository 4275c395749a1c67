"""Peak memory and time of reading a session's passes band by band, per file kind and reader.

A session of four passes (three lamps and the reflector) of W × H px, default an A4 sheet at
600 dpi (4960 × 7016), is written once per file kind into a cache folder: 16-bit RGB TIFF
uncompressed (what the scanner backends write), 16-bit RGB TIFF with deflate (strips of 16 rows,
horizontal predictor) and float RGB OpenEXR with ZIP. Then, for each kind and reader, a fresh
process opens all four passes, as ``reconstruct`` does, and reads them ``--band`` rows at a time
(every pass's band before the next band, as the normals stage reads them), calibrated to float32.
It prints the process's peak resident memory (``ru_maxrss``, which counts the pages of a memory
map that the process touched; this script's own process stays small, as a child's ``ru_maxrss``
starts from its parent's peak on Linux), its growth over the memory after the imports, VmHWM (the
peak of the child's own address space), the seconds to open the four passes, and the seconds per
pass to read them (files in the page cache).

Readers:

- ``pass reader``: ``glossscan_core.session.open_pass`` and ``PassReader.read(rows)``, which reads
  each band from the file (``glossscan_core.image_rows``);
- ``whole file``: the same pass reader reading ``glossscan_core.imageio.read_image(path).array[rows]``
  instead: a memory map of an uncompressed TIFF, the whole decoded image otherwise.

    python benchmarks/io_memory.py [--width 4960 --height 7016] [--cache out/bench-io]
                                   [--kinds tiff,tiff-deflate,exr] [--band 512] [--json PATH]
                                   [--code PATH] [--remove]

``--code PATH`` imports glossscan_core from another checkout (e.g. an older commit in a git
worktree) for the pass reader; ``--remove`` deletes the cached session files at the end.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("tiff", "tiff-deflate", "exr")
READERS = ("pass reader", "whole file")
LIGHTS = ((45.0, -90.0, "diffuse"), (45.0, 30.0, "diffuse"), (45.0, 150.0, "diffuse"), (60.0, -90.0, "specular"))


def make_session(folder: Path, kind: str, width: int, height: int) -> None:
    """Write the four passes of ``kind`` and session.json into ``folder`` (in this process)."""
    import numpy as np
    import tifffile

    from glossscan_core.geometry import direction_from_angles
    from glossscan_core.imageio import write_exr
    from glossscan_core.session import session_document, write_session
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    x = np.linspace(0, 12, width, dtype=np.float32)
    y = np.linspace(0, 17, height, dtype=np.float32)[:, None]
    passes = []
    for i, (elevation, azimuth, role) in enumerate(LIGHTS):
        # a smooth print-like pattern with scanner noise, a different shading per lamp, made in
        # bands of rows (an A3 pass at 1200 dpi is 1.7 GB of float32)
        values = np.empty((height, width, 3), np.float32 if kind == "exr" else np.uint16)
        for a in range(0, height, 1024):
            shade = 0.45 + 0.25 * np.sin(x + i) * np.cos(y[a:a + 1024] - i)
            band = shade[..., None] * np.float32([0.7, 0.8, 0.9])
            band += rng.normal(0, 0.004, band.shape).astype(np.float32)
            np.clip(band, 0, 1, out=band)
            values[a:a + 1024] = band if kind == "exr" else np.rint(band * 65535)
        name = f"pass_{i}.{'exr' if kind == 'exr' else 'tif'}"
        if kind == "exr":
            write_exr(folder / name, values, compression="zip")
        else:
            options = {"compression": "zlib", "predictor": True, "rowsperstrip": 16} if kind == "tiff-deflate" else {}
            tifffile.imwrite(folder / name, values, photometric="rgb", **options)
        del values
        passes.append({"file": name, "role": role,
                       "light": {"direction": [float(v) for v in direction_from_angles(elevation, azimuth)]}})
    write_session(folder, session_document(600.0, passes=passes))


class WholeImage:
    """A RawImage's rows as the pass reader takes them: ``[rows]`` is ``array[rows]``."""

    def __init__(self, image):
        self.array, self.max_code, self.path = image.array, image.max_code, image.path
        self.shape, self.dtype = image.shape, image.array.dtype

    def __getitem__(self, rows):
        return self.array[rows]


def measure(folder: Path, reader: str, band: int) -> dict:
    """Open every pass of the session in ``folder`` and read it band by band (in this process)."""
    import resource
    import time

    from glossscan_core.imageio import read_image
    from glossscan_core.session import load_session, open_pass
    start_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    session = load_session(folder)
    t = time.perf_counter()
    if reader == "pass reader":
        readers = [open_pass(session, p) for p in session.passes]
        opened = time.perf_counter() - t
    else:
        images = [WholeImage(read_image(p.file)) for p in session.passes]
        opened = time.perf_counter() - t
        readers = [open_pass(session, p) for p in session.passes]
        for r, image in zip(readers, images):   # the same calibration, on the whole image's rows
            r._raw.close()
            r._raw = image
    read = [r.read for r in readers]
    total = 0.0
    t = time.perf_counter()
    for a in range(0, session.height, band):
        for r in read:
            values, _ = r(slice(a, min(a + band, session.height)))
            total += float(values[::64, ::64].sum())      # use the values
    seconds = time.perf_counter() - t
    with open("/proc/self/status") as f:
        hwm = next((int(line.split()[1]) for line in f if line.startswith("VmHWM:")), None)
    return {"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "start_rss_mb": start_kb / 1024, "vm_hwm_mb": None if hwm is None else hwm / 1024,
            "open_s": opened, "s_per_pass": seconds / len(read), "passes": len(read), "checksum": total}


def child(arguments, code: Path | None = None) -> dict:
    """Run this script's ``arguments`` in a fresh process (its memory is its own) and parse its JSON."""
    env = {**os.environ, "PYTHONPATH": str(code or ROOT)}
    run = subprocess.run([sys.executable, __file__, *arguments], capture_output=True, text=True, env=env, check=False)
    if run.returncode:
        sys.exit(f"io_memory.py: {' '.join(arguments)} failed:\n{run.stderr.strip()}")
    return json.loads(run.stdout.splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=4960)
    parser.add_argument("--height", type=int, default=7016)
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "bench-io")
    parser.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated, of {', '.join(KINDS)}")
    parser.add_argument("--band", type=int, default=512, help="rows per band (reconstruct's BAND_ROWS)")
    parser.add_argument("--code", type=Path, help="import glossscan_core for the pass reader from this checkout")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the results as JSON to PATH")
    parser.add_argument("--remove", action="store_true", help="delete the cached sessions at the end")
    parser.add_argument("--make", nargs=2, metavar=("KIND", "FOLDER"), help=argparse.SUPPRESS)
    parser.add_argument("--measure", nargs=2, metavar=("READER", "FOLDER"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.make:
        make_session(Path(args.make[1]), args.make[0], args.width, args.height)
        print("{}")
        return
    if args.measure:
        print(json.dumps(measure(Path(args.measure[1]), args.measure[0], args.band)))
        return
    kinds = [k for k in args.kinds.split(",") if k]
    if set(kinds) - set(KINDS):
        parser.error(f"--kinds: {', '.join(sorted(set(kinds) - set(KINDS)))} is not one of {', '.join(KINDS)}")
    mpx = args.width * args.height / 1e6
    results = []
    print(f"{len(LIGHTS)} passes of {args.width} × {args.height} px ({mpx:.1f} Mpx, RGB), read {args.band} rows at a "
          f"time; {os.cpu_count()} cores\n")
    print("| file kind | reader | peak RSS (MB) | growth (MB) | VmHWM (MB) | open 4 passes (s) | read (s per pass) |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for kind in kinds:
        folder = args.cache / f"session-{kind}-{args.width}x{args.height}"
        if not (folder / "session.json").exists():
            child(["--make", kind, str(folder), "--width", str(args.width), "--height", str(args.height)])
        for path in sorted(folder.iterdir()):       # into the page cache: every reader starts warm
            with open(path, "rb") as f:
                while f.read(1 << 24):
                    pass
        for reader in READERS:
            code = args.code if reader == "pass reader" else None
            row = child(["--measure", reader, str(folder), "--band", str(args.band)], code)
            row.update(kind=kind, reader=reader, code=str(code or ROOT))
            results.append(row)
            print(f"| {kind} | {reader}{' (' + str(code) + ')' if code else ''} | {row['peak_rss_mb']:.0f} | "
                  f"{row['peak_rss_mb'] - row['start_rss_mb']:.0f} | {row['vm_hwm_mb']:.0f} | {row['open_s']:.2f} | "
                  f"{row['s_per_pass']:.2f} |",
                  flush=True)
        if args.remove:
            shutil.rmtree(folder)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"benchmark": "io_memory", "size_px": [args.width, args.height],
                                         "band_rows": args.band, "cpu_count": os.cpu_count(), "runs": results,
                                         "command": ["python", "benchmarks/io_memory.py", *sys.argv[1:]]},
                                        indent=1) + "\n")


if __name__ == "__main__":
    main()
