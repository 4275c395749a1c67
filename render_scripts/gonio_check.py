"""The goniometric check of the simulated materials (paper §6): σ and k measured as the paper did.

Run as ``python render_scripts/gonio_check.py [--variant glossy]`` (bpy module) or
``blender -b -P render_scripts/gonio_check.py -- ARGS``. For each gloss material of the
validation sheets a flat patch is rendered by Cycles with the light from −40° to 40° in 5°
steps, the specular component fitted with eq. (5) (``glossscan_core.gloss``), and the measured
σ, k printed beside the values the material was designed for (and set through the closed-form
Beckmann or the fitted Principled mapping of ``glossscan_core.microfacet``), and the rendered lobe
at 45° and 50°, outside the fit, divided by eq. (1) with the fitted σ, k (the scanner's lamps are
at 45°).
"""
import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "render_scripts")]

import cycles_scanner as sim  # noqa: E402
from _addon import script_argv  # noqa: E402

from glossscan_core.cycles_sheets import make_sheet  # noqa: E402
from glossscan_core.scanner import VALIDATION_SHEETS  # noqa: E402


def main(argv=None):
    argv = script_argv() if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="glossy", choices=sim.MATERIAL_VARIANTS)
    p.add_argument("--kinds", default=",".join(VALIDATION_SHEETS), help="comma-separated sheet kinds")
    args = p.parse_args(argv)
    print(f"| sheet | material | designed σ | designed k | measured σ | measured k | σ / designed | k / designed "
          f"| line-fit σ | line-fit k | effective albedo ({args.variant}) | lobe at 45° / 50°: rendered ÷ eq. 1 |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|")
    for kind in args.kinds.split(","):
        spec = make_sheet(kind, 64, 300.0, 0)
        for i, m in enumerate(spec.materials):
            g = sim.goniometric_fit(m, spec.mean_albedo(i), args.variant)
            print(f"| {kind} | {m.name} | {m.sigma:.3f} | {m.k:.3f} | {g['sigma']:.4f} | {g['k']:.4f} | "
                  f"{g['sigma'] / m.sigma:.3f} | {g['k'] / m.k:.3f} | {g['sigma_linear']:.4f} | {g['k_linear']:.4f} | "
                  + ", ".join(f"{v:.3f}" for v in g["albedo_effective"]) + " | "
                  + " / ".join(f"{c['ratio']:.3f}" for c in g["check"] if c["ratio"]) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
