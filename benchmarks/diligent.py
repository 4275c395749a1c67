"""Normal accuracy on real photographs: the DiLiGenT ball and bear objects (Shi et al. 2016/2019).

Mean angular error (°) over the object mask with all 96 lights, for least-squares and robust
photometric stereo (glossscan_core.normals.photometric_stereo). Images are read at full 16-bit depth,
each divided by its light's RGB intensity; saturated samples are invalid. The "8-bit" rows
decode the PNGs at 8 bits (value >> 8, as cv2/PIL do by default), which is how the widely
quoted plain least-squares figures (ball 4.61°, bear 9.14° measured here) arise. Seconds: the faster of
two calls (the first also loads the compiled solvers).

    python benchmarks/diligent.py --root DILIGENT_DIR [--json PATH]     (or GLOSSSCAN_DILIGENT=DILIGENT_DIR)

``--json PATH`` also writes every row as JSON (what ``tools/docs_figures.py`` renders into the docs).

DILIGENT_DIR holds the objects' folders (``ballPNG``, ``bearPNG``) as the DiLiGenT release lays
them out; the data is not part of the repository.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

import imagecodecs
import numpy as np
import scipy.io

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from glossscan_core.geometry import angular_error_deg  # noqa: E402
from glossscan_core.normals.photometric_stereo import least_squares, robust  # noqa: E402

#: environment variable naming the DiLiGenT folder (the folder holding ballPNG/, bearPNG/)
DATA_VARIABLE = "GLOSSSCAN_DILIGENT"
OBJECTS = ("ball", "bear")
REFERENCE = {"ball": 4.61, "bear": 9.14}      # plain least squares, measured here (README of the data)
TARGET_ROBUST = {"ball": 2.5, "bear": 7.3}


def data_root():
    """The DiLiGenT folder named by $GLOSSSCAN_DILIGENT, or None when it is unset."""
    value = os.environ.get(DATA_VARIABLE, "").strip()
    return Path(value) if value else None


def load(folder):
    """(raw (N, P, 3) uint16 over the mask, lights (N, 3), intensities (N, 3), true normals (P, 3))."""
    names = (folder / "filenames.txt").read_text().split()
    lights = np.loadtxt(folder / "light_directions.txt")
    intensities = np.loadtxt(folder / "light_intensities.txt").astype(np.float32)
    mask = imagecodecs.png_decode((folder / "mask.png").read_bytes())
    mask = (mask[..., 0] if mask.ndim == 3 else mask) > 0
    raw = np.stack([imagecodecs.png_decode((folder / n).read_bytes())[mask] for n in names])
    truth = scipy.io.loadmat(folder / "Normal_gt.mat")["Normal_gt"][mask]
    return raw, lights, intensities, truth / np.linalg.norm(truth, axis=1, keepdims=True)


def as_images(raw, intensities, bits):
    """Pixel stack (N, P, 1, 3) normalised by the light intensities, and validity (N, P, 1)."""
    codes, top = (raw >> 8, 255) if bits == 8 else (raw, 65535)
    values = codes.astype(np.float32) / top / intensities[:, None, :]
    return values[:, :, None, :], (codes.max(axis=2) < top)[:, :, None]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=data_root(),
                        help=f"the DiLiGenT folder (holding ballPNG/, bearPNG/); default ${DATA_VARIABLE}")
    parser.add_argument("--json", type=Path, metavar="PATH",
                        help="also write the rows as JSON to PATH (atomically)")
    args = parser.parse_args()
    if args.root is None:
        parser.error(f"say where the DiLiGenT data is: --root DIR or {DATA_VARIABLE}=DIR")
    missing = [name for name in OBJECTS if not (args.root / f"{name}PNG").is_dir()]
    if missing:
        parser.error(f"{args.root} has no {', '.join(n + 'PNG' for n in missing)} folder: point --root at "
                     "the folder that holds the DiLiGenT objects")
    print("| object | method | decode | mean ° | median ° | p95 ° | seconds | reference |")
    print("|---|---|---|---:|---:|---:|---:|---|")
    rows = []
    for name in OBJECTS:
        raw, lights, intensities, truth = load(args.root / f"{name}PNG")
        for method, solve in (("least squares", least_squares), ("robust", robust)):
            for bits in (16, 8):
                images, valid = as_images(raw, intensities, bits)
                seconds = np.inf
                for _ in range(2):          # the fastest of two: the first call also loads the compiled solver
                    t = time.perf_counter()
                    result = solve(images, lights, valid if method == "robust" else None)
                    seconds = min(seconds, time.perf_counter() - t)
                err = angular_error_deg(result.normal[:, 0], truth)
                ref = (f"{REFERENCE[name]}° measured before" if method == "least squares" and bits == 8 else
                       f"target ≤ {TARGET_ROBUST[name]}°" if method == "robust" and bits == 16 else "")
                print(f"| {name} | {method} | {bits}-bit | {err.mean():.2f} | {np.median(err):.2f} | "
                      f"{np.percentile(err, 95):.2f} | {seconds:.2f} | {ref} |", flush=True)
                rows.append({"object": name, "method": method, "bits": bits, "mean_deg": float(err.mean()),
                             "median_deg": float(np.median(err)), "p95_deg": float(np.percentile(err, 95)),
                             "seconds": round(seconds, 3), "reference": ref, "pixels": int(truth.shape[0]),
                             "lights": int(lights.shape[0]), "unsolved": int(np.count_nonzero(result.unsolved))})
    if args.json is not None:
        write_json(args.json, {"benchmark": "diligent", "objects": list(OBJECTS), "rows": rows,
                               "reference_least_squares_8bit": REFERENCE, "target_robust_16bit": TARGET_ROBUST,
                               "command": ["python", "benchmarks/diligent.py", *sys.argv[1:]]})


def write_json(path, data):
    """``data`` as indented JSON in ``path``, written to a temporary file and renamed into place."""
    from glossscan_core.imageio import atomic_write_text
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


if __name__ == "__main__":
    main()
