"""The global methods in bands: two-lamp photometric stereo and shape from shading on a sheet too
large to hold whole, against the same sheet held whole and against the truth.

A forward-model two-ink glossy print (``glossscan_core.synthetic``, seed 4) under two lamps and
under one lamp, each with the reflector pass, is reconstructed twice with the sheet stage on every
second row and column: held whole, and in bands of ``--band-rows`` rows (``reconstruct
--band-rows``). The table gives each run's mean normal error against the true normals, how far the
banded maps lie from the whole ones (``benchmarks/memory.py``'s agreement, away from the seams and
at them) and the seams: the banded maps' mean row-to-row change of the normal across each seam over
the whole sheet's change across the same rows (1: the seam does not show).

    python benchmarks/bands.py [--json PATH]
"""
import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.memory import agreement  # noqa: E402
from glossscan_core.geometry import angular_error_deg  # noqa: E402
from glossscan_core.maps import MapSet  # noqa: E402
from glossscan_core.reconstruct import reconstruct  # noqa: E402
from glossscan_core.synthetic import synthetic_sheet, write_synthetic_session  # noqa: E402

#: (geometry, sheet rows, columns, band rows): bands of a few hundred rows, each with its overlap
CASES = (("two-lamp", 768, 512, 384), ("one-lamp", 576, 384, 288))


def seam_ratios(banded, whole, starts):
    """Per seam: mean |Δn| between its two rows in the banded normals over the same in the whole ones."""
    return [round(float(np.abs(banded[s] - banded[s - 1]).mean() / max(np.abs(whole[s] - whole[s - 1]).mean(), 1e-9)), 3)
            for s in starts[1:]]


def measure(geometry, height, width, band_rows, folder):
    """One case's row: the two runs' errors against the truth, their agreement and the seams."""
    sheet = synthetic_sheet("print", size=(height, width), seed=4)
    write_synthetic_session(sheet, folder / "session", geometry, seed=1)
    row = {"geometry": geometry, "size_px": [width, height], "band_rows": band_rows}
    maps = {}
    for name, rows in (("banded", band_rows), ("whole", None)):
        t = time.perf_counter()
        report = reconstruct(folder / "session", folder / name, sheet_pixels=height * width // 4,
                             **({"band_rows": rows} if rows else {}))
        row[f"{name}_s"] = round(time.perf_counter() - t, 1)
        row["method"] = report["method"]
        if rows:
            row["band_starts"] = report["tiling"]["band_starts"]
        maps[name] = MapSet.read(folder / name).normal
        row[f"{name}_error_deg"] = round(float(angular_error_deg(maps[name].reshape(-1, 3),
                                                                 sheet.normal.reshape(-1, 3)).mean()), 3)
    row["agreement"] = agreement(folder / "banded", folder / "whole", row["band_starts"])
    row["seam_ratio"] = seam_ratios(maps["banded"], maps["whole"], row["band_starts"])
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the rows as JSON to PATH (atomically)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for geometry, height, width, band_rows in CASES:
            print(f"{geometry}: {width} × {height} px, held whole and in bands of {band_rows} rows …", flush=True)
            rows.append(measure(geometry, height, width, band_rows, Path(tmp) / geometry))
    print("\n| lights | method | px | bands | error held whole ° | error in bands ° | apart, mean ° | apart, p99 ° "
          "| σ apart, median | k apart, median | seams (Δ banded / Δ whole) |\n|---|---|---|---|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        a = r["agreement"]["away from seams"]
        print(f"| {r['geometry']} | {r['method']} | {r['size_px'][0]} × {r['size_px'][1]} | {len(r['band_starts'])} "
              f"| {r['whole_error_deg']:.2f} | {r['banded_error_deg']:.2f} | {a['normal_mean_deg']:.2f} "
              f"| {a['normal_p99_deg']:.1f} | {100 * a['sigma_rel_median']:.2f} % | {100 * a['k_rel_median']:.2f} % "
              f"| {', '.join(f'{s:.2f}' for s in r['seam_ratio'])} |")
    if args.json is not None:
        from glossscan_core.imageio import atomic_write_text
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps({"benchmark": "bands", "cpu_count": os.cpu_count(), "rows": rows,
                                                 "command": ["python", "benchmarks/bands.py", *sys.argv[1:]]},
                                                indent=1) + "\n")


if __name__ == "__main__":
    main()
