"""Render a simulated scan of a synthetic sheet in Cycles and write a session folder (format v1).

Run as ``python render_scripts/render_session.py --out DIR [--sheet print] [--geometry three-light]
[--size 256] [--samples 16] [--bit-depth 16] [--variant glossy] [--lamp directional] [--seed 0]``
(bpy module) or ``blender -b -P render_scripts/render_session.py -- ARGS``. The folder holds the
passes, session.json and truth/ (true maps as EXR, gonio.json with the goniometric σ, k).
"""
import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "render_scripts")]

import cycles_scanner as sim  # noqa: E402
from _addon import script_argv  # noqa: E402

from glossscan_core.errors import GlossScanError  # noqa: E402
from glossscan_core.scanner import ALL_GEOMETRIES, CYCLES_SHEETS  # noqa: E402


def main(argv=None):
    argv = script_argv() if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="session folder to write (must not exist or be empty)")
    p.add_argument("--sheet", default="print", choices=CYCLES_SHEETS)
    p.add_argument("--geometry", default="three-light", choices=ALL_GEOMETRIES)
    p.add_argument("--size", type=int, default=256, help="pixels (square sheet)")
    p.add_argument("--dpi", type=float, default=300.0)
    p.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    p.add_argument("--bit-depth", type=int, default=16, choices=(8, 16))
    p.add_argument("--variant", default="glossy", choices=sim.MATERIAL_VARIANTS)
    p.add_argument("--lamp", default="directional", choices=("directional", "linear"),
                   help="lamps as suns, or a linear lamp moved like a carriage (rendered in bands)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        out = sim.render_session(args.out, args.sheet, args.geometry, size=args.size, dpi=args.dpi,
                                 samples=args.samples, bit_depth=args.bit_depth, seed=args.seed,
                                 variant=args.variant, lamp=args.lamp)
    except GlossScanError as exc:
        print(f"render_session: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote a Cycles-rendered {args.geometry} scan of a {args.sheet!r} sheet to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
