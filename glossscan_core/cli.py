"""The ``glossscan`` command line: reconstruct, info, synth, relight and demo."""
import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from .errors import GlossScanError, OutputExistsError

DEMO_MARKER = ".glossscan-demo"


def _progress(quiet):
    if quiet:
        return lambda message: None
    return lambda message: print(f"  {message}", file=sys.stderr, flush=True)


def cmd_reconstruct(args):
    from .pipeline import reconstruct
    report = reconstruct(args.session, args.out, method=args.method, force=args.force, window=args.window,
                         max_regions=args.max_regions, progress=_progress(args.quiet))
    print(summarise_report(report))
    return 0


def cmd_info(args):
    from .session import check_session, describe_session, load_session
    problems = check_session(args.session)
    if not problems:
        print(describe_session(load_session(args.session)))
        from .pipeline import choose_method
        try:
            method, reason = choose_method(load_session(args.session))
            print(f"method auto: {method} ({reason})")
        except GlossScanError as exc:
            problems.append(str(exc))
    for p in problems:
        print(f"problem: {p}")
    return 1 if problems else 0


def cmd_synth(args):
    from .synthetic import synthetic_sheet, write_synthetic_session
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise OutputExistsError(f"{out} exists and is not empty; choose another --out")
    maps = synthetic_sheet(args.kind, (args.size, args.size), args.dpi, seed=args.seed)
    write_synthetic_session(maps, out, args.geometry, args.bit_depth, seed=args.seed, file_format=args.format)
    print(f"wrote a simulated {args.geometry} scan of a {args.kind!r} sheet to {out}")
    return 0


def cmd_relight(args):
    from .imageio import write_png16
    from .relight import load_maps, relight, to_display
    out = Path(args.out)
    if out.exists() and not args.force:
        raise OutputExistsError(f"{out} exists; choose another --out or pass --force")
    image = relight(*load_maps(args.maps), args.elevation, args.azimuth)
    write_png16(out, to_display(image))
    print(f"wrote {out}")
    return 0


def cmd_demo(args):
    """The main job on the built-in default: simulate a scan, reconstruct, relight, compare."""
    from .geometry import angular_error_deg
    from .imageio import write_png16
    from .pipeline import reconstruct
    from .relight import load_maps, relight, to_display
    from .synthetic import synthetic_sheet, write_synthetic_session
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        if not (args.force and (out / DEMO_MARKER).exists()):
            raise OutputExistsError(f"{out} exists and is not empty; choose another --out"
                                    + (" (--force replaces only an earlier demo folder)" if args.force else
                                       " or pass --force to replace an earlier demo"))
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / DEMO_MARKER).write_text("made by glossscan demo; --force may replace this folder\n")
    t0 = time.perf_counter()
    truth = synthetic_sheet(args.kind, (args.size, args.size), args.dpi, seed=args.seed)
    session = write_synthetic_session(truth, out / "session", "three-light", 16, seed=args.seed)
    print(f"1. simulated a three-light scan of a {args.size}×{args.size} px {args.kind!r} sheet: {session}")
    report = reconstruct(session, out / "maps", progress=_progress(args.quiet))
    print(f"2. reconstructed the maps: {out / 'maps'}")
    albedo, normal, sigma, k = load_maps(out / "maps")
    lit = relight(albedo, normal, sigma, k, args.elevation, args.azimuth)
    write_png16(out / "relit.png", to_display(lit))
    reference = relight(truth.albedo, truth.normal, truth.sigma, truth.k, args.elevation, args.azimuth)
    write_png16(out / "relit_truth.png", to_display(reference))
    psnr = 10 * np.log10(1.0 / np.mean((np.clip(lit, 0, 1) - np.clip(reference, 0, 1)) ** 2))
    print(f"3. relit under a light at elevation {args.elevation}°, azimuth {args.azimuth}°: {out / 'relit.png'}")
    err = angular_error_deg(normal, truth.normal)
    print(summarise_report(report))
    print("compared with the true maps:")
    print(f"  normal error      mean {err.mean():.2f}°  p95 {np.percentile(err, 95):.2f}°  max {err.max():.2f}°")
    print(f"  albedo error      mean {np.abs(albedo - truth.albedo).mean():.4f} (reflectance)")
    if sigma is not None:
        for name, est, true in (("σ", sigma, truth.sigma), ("k", k, truth.k)):
            rel = np.abs(est / true - 1)
            print(f"  {name} per pixel       median relative error {np.median(rel):.1%}, p95 {np.percentile(rel, 95):.1%}")
    print(f"  relit PSNR        {psnr:.1f} dB against the true sheet under the same light")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def summarise_report(report):
    """A few lines of a reconstruct report for the terminal."""
    lines = [f"method: {report['method']} ({report['method_reason']})",
             f"size: {report['size_px'][0]}×{report['size_px'][1]} px = "
             f"{report['size_mm'][0]:.1f}×{report['size_mm'][1]:.1f} mm at {report['dpi']:g} dpi",
             "clipped pixels: " + ", ".join(f"{f} {n}" for f, n in report["clipped_pixels"].items())]
    for r in report["regions"]:
        line = f"region {r['label']}: {r['pixels']} px, albedo {r['albedo_mean']}"
        if "sigma" in r:
            line += (f", σ {r['sigma']:.4f} rad, k {r['k']:.4f} (paper's linear fit σ {r['sigma_linear']:.4f}, "
                     f"k {r['k_linear']:.4f}; confidence {r['confidence']:.2f})" if not r["matte"] else ", matte")
        lines.append(line)
    if report.get("gloss") is None:
        lines.append("gloss: no specular (reflector) pass, σ and k not estimated")
    lines.append(f"time: {report['timings_s']['total']:.2f} s")
    return "\n".join(lines)


def build_parser():
    from .pipeline import METHODS
    from .synthetic import GEOMETRIES, SHEET_KINDS
    parser = argparse.ArgumentParser(prog="glossscan", description="Flat-bed gloss scanning: passes in, maps out.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("reconstruct", help="estimate the maps of a session folder")
    p.add_argument("session", help="session folder holding session.json")
    p.add_argument("--out", required=True, help="output folder (must not exist or be empty, unless --force)")
    p.add_argument("--method", default="auto", choices=METHODS)
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--window", type=int, default=31, help="window of the per-pixel gloss fit, pixels (odd)")
    p.add_argument("--max-regions", type=int, default=6, help="most colour regions for the per-region gloss fit")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("info", help="print what a session holds and anything wrong with it")
    p.add_argument("session")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("synth", help="write a simulated scan of a synthetic sheet (forward model)")
    p.add_argument("--out", required=True)
    p.add_argument("--kind", default="bumps", choices=SHEET_KINDS)
    p.add_argument("--geometry", default="three-light", choices=list(GEOMETRIES))
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--dpi", type=float, default=300.0)
    p.add_argument("--bit-depth", type=int, default=16, choices=(8, 16))
    p.add_argument("--format", default="png", choices=("png", "tiff"))
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("relight", help="render a map set under a directional light")
    p.add_argument("maps", help="a reconstruct output folder")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--elevation", type=float, default=30.0, help="degrees above the sheet")
    p.add_argument("--azimuth", type=float, default=45.0, help="degrees from +x toward +y (up the image)")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_relight)

    p = sub.add_parser("demo", help="the main job on the built-in default sheet: simulate, reconstruct, relight")
    p.add_argument("--out", default="out/demo")
    p.add_argument("--kind", default="print", choices=SHEET_KINDS)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--dpi", type=float, default=300.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--elevation", type=float, default=30.0)
    p.add_argument("--azimuth", type=float, default=45.0)
    p.add_argument("--force", action="store_true", help="replace an earlier demo folder")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except GlossScanError as exc:
        print(f"glossscan: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
