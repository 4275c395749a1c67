"""Height integration in bands of rows (``height_bands``) beside the whole-sheet solve: prints two Markdown tables.

1. Accuracy on 600 × 400 px sheets at 200 dpi (the test suite's): corpus reliefs (Gaussian bumps,
   on which the tests' figures were chosen; ridges and crumple, on which they are checked) on a sheet
   tilted 8° and bowed 4 mm, normals noisy by 0°, 1° or 3°, bands of 128 rows, coarse blocks of 4
   and 8 px. RMS of the banded height less the whole sheet's least squares solved in float64, and of
   the shipped whole-sheet float32 result less the same, as % of the relief's RMS; the worst seam:
   the RMS over columns of the excess row-to-row change in the blend zones, over the relief's own.
2. Speed and memory on a large sheet (default A4 at 600 dpi, 4960 × 7016 px: sinusoidal relief,
   tilt and bow, normals noisy by 1°, stored as a float32 .npy read by memory map): seconds and
   peak memory of ``height_from_normals`` and of ``height_bands`` (writing its bands into a
   memory-mapped .npy), each in a fresh process. Peak memory is what numpy allocates (tracemalloc):
   mapped file pages, which the kernel can drop, are not counted. Then both against the true surface.

Usage: python benchmarks/height.py [--width 4960 --height 7016] [--band-rows 512] [--cache out/bench-height]
                                   [--no-accuracy] [--no-speed]
"""
import argparse
import json
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from scipy import fft

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from glossscan_core import corpus
from glossscan_core.geometry import gradients_from_normals, normals_from_gradients
from glossscan_core.normals.height import (
    BAND_OVERLAP_ROWS,
    assemble_bands,
    height_bands,
    height_from_normals,
)
from glossscan_core.synthetic import normals_from_height

SMALL_DPI = 200.0
SMALL_SHAPE = (600, 400)
SMALL_BAND_ROWS = 128
FAMILIES = ((0, "tune"), (1, "tune"), (2, "check"), (9, "check"), (4, "check"), (11, "check"))


def least_squares_float64(p, q):
    """The whole field's least-squares height in pixels, median 0: integrate_gradients' discrete problem in float64."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    h, w = p.shape
    div = np.zeros((h, w))
    face = 0.5 * (p[:, 1:] + p[:, :-1])
    div[:, :-1] += face
    div[:, 1:] -= face
    face = -0.5 * (q[1:] + q[:-1])
    div[:-1] += face
    div[1:] -= face
    eigen = (2 * np.cos(np.pi * np.arange(h) / h) - 2)[:, None] + (2 * np.cos(np.pi * np.arange(w) / w) - 2)[None]
    eigen[0, 0] = 1.0
    d = fft.dctn(div, norm="ortho") / eigen
    d[0, 0] = 0.0
    z = fft.idctn(d, norm="ortho")
    return z - np.median(z[:: max(1, h // 512), :: max(1, w // 512)])


def rms(a):
    return float(np.sqrt(np.mean(np.square(a, dtype=np.float64))))


def accuracy_table():
    h, w = SMALL_SHAPE
    pitch = 25.4 / SMALL_DPI
    yy, xx = np.mgrid[0:h, 0:w] * pitch
    bow = ((xx - xx.mean()) / xx.max()) ** 2 + ((yy - yy.mean()) / yy.max()) ** 2
    plane = np.tan(np.radians(8.0)) * (0.6 * xx + 0.8 * yy) + 4.0 * bow
    print(f"Banded ({SMALL_BAND_ROWS}-row bands, overlap {BAND_OVERLAP_ROWS}) vs whole-sheet height, "
          f"{h} × {w} px at {SMALL_DPI:g} dpi, tilted 8° and bowed 4 mm\n")
    print("| relief (seed, set) | relief RMS µm | noise | whole float32 − float64 | "
          "banded − float64, 4 px blocks | seam | banded − float64, 8 px blocks | seam |")
    print("|---|---|---|---|---|---|---|---|")
    for seed, split in FAMILIES:
        relief = corpus.corpus_sheet(seed, h, SMALL_DPI).height[:, :w].astype(np.float64)
        relief -= relief.mean()
        for noise_deg in (0.0, 1.0, 3.0):
            normal = normals_from_height(relief + plane, SMALL_DPI)
            if noise_deg:
                normal += np.random.default_rng(seed).normal(0, np.radians(noise_deg), normal.shape).astype(np.float32)
                normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
            exact = least_squares_float64(*gradients_from_normals(normal)) * pitch
            whole = height_from_normals(normal, pitch)
            cells = [f"{corpus.entry(seed).relief} ({seed}, {split})", f"{relief.std() * 1000:.1f}", f"{noise_deg:g}°",
                     f"{rms(whole - exact) / relief.std():.3%}"]
            for coarse_pixels in (15_000, 3_750):
                z = assemble_bands(height_bands(lambda rows, normal=normal: normal[rows], h, w, pitch, SMALL_BAND_ROWS,
                                                coarse_pixels=coarse_pixels), h, w)
                seam = 0.0
                for a in range(SMALL_BAND_ROWS, h, SMALL_BAND_ROWS):
                    for row in range(a - BAND_OVERLAP_ROWS, min(a + BAND_OVERLAP_ROWS + 1, h)):
                        step, own = z[row] - z[row - 1], exact[row] - exact[row - 1]
                        seam = max(seam, rms(step - own) / rms(own - own.mean()))
                cells += [f"{rms(z - exact) / relief.std():.3%}", f"{seam:.4f}"]
            print("| " + " | ".join(cells) + " |", flush=True)
    print()


# --------------------------------------------------------------------------- speed and memory

def large_surface(rows, width, pitch):
    """True height (mm) and its gradients (per pixel) on ``rows`` of the large sheet: relief, tilt 8° and bow."""
    r = np.arange(rows.start, rows.stop, dtype=np.float64)[:, None] * pitch     # mm down the sheet
    x = np.arange(width, dtype=np.float64)[None, :] * pitch
    z = np.tan(np.radians(8.0)) * (0.6 * x + 0.8 * r) + 4e-6 * ((x - 210.0) ** 2 + (r - 297.0) ** 2)
    dz_dx = np.tan(np.radians(8.0)) * 0.6 + 8e-6 * (x - 210.0)
    dz_dr = np.tan(np.radians(8.0)) * 0.8 + 8e-6 * (r - 297.0)
    for amplitude, wavelength, angle in ((0.05, 1.3, 0.3), (0.08, 3.7, 1.9), (0.12, 9.0, 2.6), (0.2, 31.0, 0.9)):
        kx, kr = 2 * np.pi / wavelength * np.cos(angle), 2 * np.pi / wavelength * np.sin(angle)
        z = z + amplitude * np.sin(kx * x + kr * r)
        dz_dx = dz_dx + amplitude * kx * np.cos(kx * x + kr * r)
        dz_dr = dz_dr + amplitude * kr * np.cos(kx * x + kr * r)
    return z, dz_dx * pitch, dz_dr * pitch                      # gradients in mm per pixel = px per px · pitch


def write_large_normals(path, height, width, pitch):
    out = np.lib.format.open_memmap(path.with_suffix(".part.npy"), mode="w+", dtype=np.float32, shape=(height, width, 3))
    rng = np.random.default_rng(0)
    for a in range(0, height, 512):
        rows = slice(a, min(a + 512, height))
        _, dz_dx, dz_dr = large_surface(rows, width, pitch)
        n = normals_from_gradients(dz_dx / pitch, -dz_dr / pitch)
        n += rng.normal(0, np.radians(1.0), n.shape).astype(np.float32)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        out[rows] = n
    out.flush()
    del out
    path.with_suffix(".part.npy").replace(path)


def child(mode, normals_path, out_path, pitch, band_rows):
    normal = np.load(normals_path, mmap_mode="r")
    h, w = normal.shape[:2]
    tracemalloc.start()
    start = time.perf_counter()
    if mode == "whole":
        z = height_from_normals(normal, pitch)
        seconds, peak = time.perf_counter() - start, tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        np.save(out_path, z)
    else:
        out = np.lib.format.open_memmap(out_path, mode="w+", dtype=np.float32, shape=(h, w))
        for rows, z in height_bands(lambda rows: normal[rows], h, w, pitch, band_rows):
            out[rows] = z
        seconds, peak = time.perf_counter() - start, tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        out.flush()
    print(json.dumps({"seconds": seconds, "peak_bytes": peak}))


def speed_table(width, height, band_rows, cache, dpi=600.0):
    pitch = 25.4 / dpi
    cache.mkdir(parents=True, exist_ok=True)
    normals = cache / f"normals-{width}x{height}.npy"
    if not normals.exists():
        t = time.perf_counter()
        write_large_normals(normals, height, width, pitch)
        print(f"(simulated the normals in {time.perf_counter() - t:.0f} s: {normals})\n")
    runs = {}
    for mode in ("whole", "bands"):
        done = subprocess.run([sys.executable, __file__, "--child", mode, "--normals", str(normals),
                               "--out", str(cache / f"{mode}.npy"), "--pitch", repr(pitch),
                               "--band-rows", str(band_rows)], capture_output=True, text=True, check=True)
        runs[mode] = json.loads(done.stdout.strip().splitlines()[-1])
    whole = np.load(cache / "whole.npy", mmap_mode="r")
    bands = np.load(cache / "bands.npy", mmap_mode="r")
    chunks = [slice(a, min(a + 512, height)) for a in range(0, height, 512)]
    means = [float(np.mean(a, dtype=np.float64)) for a in (whole, bands)]
    true_mean = sum(float(large_surface(rows, width, pitch)[0].sum()) for rows in chunks) / (height * width)
    sums = np.zeros(3)            # Σ (b − w)², Σ (w − t)², Σ (b − t)², each less its mean
    for rows in chunks:
        t = large_surface(rows, width, pitch)[0] - true_mean
        w_, b_ = whole[rows] - means[0], bands[rows] - means[1]
        sums += [np.sum((b_ - w_) ** 2), np.sum((w_ - t) ** 2), np.sum((b_ - t) ** 2)]
    sums[...] = sums / (height * width)
    b_w, w_t, b_t = np.sqrt(sums) * 1000
    print(f"{width} × {height} px at {dpi:g} dpi ({width * height / 1e6:.1f} Mpx), bands of {band_rows} rows, "
          f"overlap {BAND_OVERLAP_ROWS}; normals read from a memory-mapped .npy\n")
    print("| integration | seconds | peak MiB (numpy) | RMS vs true surface µm |")
    print("|---|---|---|---|")
    for mode, name, error in (("whole", "height_from_normals (whole sheet)", w_t), ("bands", "height_bands", b_t)):
        print(f"| {name} | {runs[mode]['seconds']:.1f} | {runs[mode]['peak_bytes'] / 2**20:.0f} | {error:.2f} |")
    print(f"\nbanded − whole: RMS {b_w:.3f} µm\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=4960)
    ap.add_argument("--height", type=int, default=7016)
    ap.add_argument("--band-rows", type=int, default=512)
    ap.add_argument("--cache", type=Path, default=ROOT / "out" / "bench-height")
    ap.add_argument("--no-accuracy", action="store_true", help="leave out the accuracy table")
    ap.add_argument("--no-speed", action="store_true", help="leave out the speed and memory table")
    ap.add_argument("--child", choices=("whole", "bands"), help=argparse.SUPPRESS)
    ap.add_argument("--normals", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--pitch", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, args.normals, args.out, args.pitch, args.band_rows)
        return 0
    if not args.no_accuracy:
        accuracy_table()
    if not args.no_speed:
        speed_table(args.width, args.height, args.band_rows, args.cache)
    return 0


if __name__ == "__main__":
    sys.exit(main())
