"""Colour and spectral accuracy on simulated scans: prints three Markdown tables.

1. Scanner characterisation on a simulated ColorChecker scan (white-LED lamp, Nikon 5100
   sensitivities, 16-bit, noise): ΔE2000 before/after, leave-one-out, and on held-out spectra.
2. Spectral estimation from 3, 6 and 9 bands (white LED, + halogen A, + RGB LED lamp passes):
   reflectance RMSE and ΔE2000 under D65 and A on the 24 ColorChecker patches (the Wiener
   prior is trained on other spectra: CIE TCS, NIST CQS, PMC).
3. A metameric pair (equal under D65 for the CIE observer and for the scanner's RGB, built from
   basis spectra): ΔE2000 between its two patches under D65 and A, truth vs RGB vs spectral path.

Usage: python benchmarks/colour.py [--dpi 40] [--seed 0] [--json PATH]

``--json PATH`` also writes the three tables as printed (what ``tools/docs_figures.py`` renders).
"""
import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

# This file is named colour.py: keep its folder off sys.path so `import colour` finds colour-science.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import colour

from glossscan_core import colorimetry as sp  # noqa: E402
from glossscan_core.colorimetry.correction import METHODS, characterise
from glossscan_core.colorimetry.chart import ChartLayout, measure_patches, patch_centres
from glossscan_core.colorimetry.spaces import delta_e_2000
from glossscan_core.session import load_session, open_pass  # noqa: E402
from glossscan_core.synthetic import CHART_LAMPS, CHART_SENSOR, write_chart_session  # noqa: E402


def _de(a_lab, b_lab):
    with sp.quiet():
        return colour.delta_E(a_lab, b_lab, method="CIE 2000")


def band_values(session_dir, corners, layout=None):
    """Patch means (P, N) of every band pass (value / s_z) of a chart session."""
    s = load_session(session_dir)
    centres = patch_centres(corners, layout) if layout else patch_centres(corners)
    half = 0.25 * np.linalg.norm(centres[1] - centres[0])
    return np.concatenate([measure_patches(open_pass(s, p).read()[0] / np.float32(p.light.direction[2]),
                                           centres, half)[0] for p in s.passes], axis=1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dpi", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, metavar="PATH", help="also write the tables as JSON to PATH (atomically)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    tables = io.StringIO()
    with tempfile.TemporaryDirectory(prefix="glossscan-colour-") as scratch, contextlib.redirect_stdout(tables):
        run(args, Path(scratch))
    print(tables.getvalue(), end="")
    seconds = time.perf_counter() - t0
    print(f"(benchmark took {seconds:.1f} s)")
    if args.json:
        from glossscan_core.imageio import atomic_write_text
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps({"benchmark": "colour", "dpi": args.dpi, "seed": args.seed,
                                                 "seconds": round(seconds, 1), "markdown": tables.getvalue()},
                                                indent=1) + "\n")
    return 0


def run(args, tmp):
    chart = write_chart_session(tmp / "chart", dpi=args.dpi, lamps=CHART_LAMPS, seed=args.seed,
                                angle_deg=2.0, offset_mm=(3.0, -2.0))
    corners = load_session(chart).document["metadata"]["chart"]["corners_px"]

    # 1. characterisation ------------------------------------------------------------------------
    names, train_fine = sp.reflectance_set("training", sp.FINE_SHAPE)
    led = sp.band_response(CHART_SENSOR, CHART_LAMPS[0], shape=sp.FINE_SHAPE)
    held_rgb, held_xyz = train_fine @ led.T, sp.reflectance_to_xyz(train_fine, "D65", sp.FINE_SHAPE)
    print(f"### 1. Scanner characterisation (simulated ColorChecker, {CHART_SENSOR}, {CHART_LAMPS[0]} lamp, "
          f"{args.dpi:g} dpi, 16-bit)\n")
    print("| correction | located | ΔE00 before mean / max | after mean / max | leave-one-out mean / max "
          "| held-out spectra (59) mean / max |")
    print("|---|---|---:|---:|---:|---:|")
    results = {}
    for method in METHODS:
        for located, c in (("given corners", corners), ("automatic", None)):
            r = characterise(chart, corners=c, method=method, pass_index=0)
            s = r.summary()
            held = delta_e_2000(r.correction.to_xyz(held_rgb), held_xyz)
            results[(method, located)] = r
            print(f"| {method} | {located} | {s['before']['mean']:.2f} / {s['before']['max']:.2f} | "
                  f"{s['after']['mean']:.2f} / {s['after']['max']:.2f} | {s['cross_validated']['mean']:.2f} / "
                  f"{s['cross_validated']['max']:.2f} | {held.mean():.2f} / {held.max():.2f} |")
    print("\nHeld-out spectra: CIE 13.3 TCS01–14, NIST CQS 9.0 VS1–15 and the PMC chart through the same "
          "lamp and sensor (band model, noise-free), corrected by the chart's fit.\n")

    # 2. spectral estimation ---------------------------------------------------------------------
    v = band_values(chart, corners)
    _, truth = sp.reflectance_set("BabelColor Average", sp.FINE_SHAPE)
    truth10 = sp.reflectance_set("BabelColor Average")[1]
    responses = load_session(chart)
    responses = sp.session_band_responses(responses)[0]
    print("### 2. Spectral reflectance from multi-band scans (24 ColorChecker patches; prior trained on "
          "TCS + CQS + PMC, 59 spectra, no ColorChecker)\n")
    print("| bands | passes | reflectance RMSE | ΔE00 D65 mean / max | ΔE00 A mean / max |")
    print("|---:|---|---:|---:|---:|")
    train10 = sp.reflectance_set("training")[1]
    nearest = np.sqrt(((train10[:, None] - truth10[None]) ** 2).mean(axis=-1)).min(axis=1)
    far = train10[nearest >= 0.03]
    for n, prior in ((3, None), (6, None), (9, None), (9, far)):
        est = sp.wiener_estimator(responses[:n], training=prior).estimate(v[:, :n])
        rmse = float(np.sqrt(((est - truth10) ** 2).mean()))
        cells = []
        for ill in ("D65", "A"):
            de = _de(sp.xyz_to_lab(sp.reflectance_to_xyz(est, ill), ill),
                     sp.xyz_to_lab(sp.reflectance_to_xyz(truth, ill, sp.FINE_SHAPE), ill, sp.FINE_SHAPE))
            cells.append(f"{de.mean():.2f} / {de.max():.2f}")
        note = "" if prior is None else f" (prior: the {len(far)} training spectra ≥ 0.03 RMSE from every patch)"
        print(f"| {n} | {' + '.join(CHART_LAMPS[:n // 3])}{note} | {rmse:.4f} | {cells[0]} | {cells[1]} |")
    print("\nRMSE against the reference spectra sampled at 10 nm (380–730 nm); colours against the 5 nm "
          "reference. The scan is rendered on 5 nm, the estimate works on 10 nm. No training spectrum is a "
          f"ColorChecker patch, but some are near one (nearest RMSE {nearest.min():.3f}); the last row leaves "
          "those out.\n")

    # 3. metameric pair --------------------------------------------------------------------------
    rho1, rho2 = sp.metameric_pair("D65", "A", blind=led, shape=sp.FINE_SHAPE)
    layout = ChartLayout(rows=2, cols=2, pitch_mm=44.5, patch_mm=40.0, card_mm=(100.0, 100.0))
    pair = write_chart_session(tmp / "pair", chart=np.stack([rho1, rho2, rho2, rho1]), dpi=args.dpi,
                               lamps=CHART_LAMPS, seed=args.seed + 1, angle_deg=1.0, layout=layout)
    pc = load_session(pair).document["metadata"]["chart"]["corners_px"]
    pv = band_values(pair, pc, layout)[:2]
    correction = results[("root-polynomial", "given corners")].correction
    rgb_albedo = correction.apply(pv[:, :3])
    est = sp.wiener_estimator(responses).estimate(pv)
    print("### 3. A metameric pair: equal under D65 (CIE 1931 2° and the scanner's RGB), different under A\n")
    print("| path | ΔE00 between the two patches under D65 | under A |")
    print("|---|---:|---:|")
    rows = []
    for ill in ("D65", "A"):
        lab = lambda r, shape=sp.SHAPE: sp.xyz_to_lab(sp.reflectance_to_xyz(r, ill, shape), ill, shape)  # noqa: E731
        truth_de = float(_de(lab(rho1, sp.FINE_SHAPE), lab(rho2, sp.FINE_SHAPE)))
        alb, light = sp.relight_rgb(rgb_albedo, ill)
        seen = sp.xyz_to_lab(_working_xyz(alb * light.astype(np.float32)), ill)
        rgb_de = float(_de(seen[0], seen[1]))
        alb, light = sp.relight_reflectance(est, ill)
        seen = sp.xyz_to_lab(_working_xyz(alb * light.astype(np.float32)), ill)
        spec_de = float(_de(seen[0], seen[1]))
        rows.append((truth_de, rgb_de, spec_de))
    for label, i in (("truth (reference spectra)", 0), ("RGB path (scanner RGB, characterised)", 1),
                     ("spectral path (9 bands, Wiener)", 2)):
        print(f"| {label} | {rows[0][i]:.2f} | {rows[1][i]:.2f} |")
    print(f"\nPair built from the first 10 principal components of the training spectra (ρ₁ = their mean, "
          f"ρ₂ = ρ₁ + B·c with c in the null space of the D65 observer and of the scanner's RGB); both patches "
          f"scanned in one simulated session. Colours are albedo·light from `relight_rgb` / "
          f"`relight_reflectance`, in L*a*b* relative to the illuminant's white.\n")


def _working_xyz(rgb):
    from glossscan_core.colorimetry.spaces import working_to_xyz
    return working_to_xyz(rgb)


if __name__ == "__main__":
    sys.exit(main())
