"""Colour spaces: CIE XYZ ↔ Blender's scene-linear working spaces, and ΔE2000.

The working spaces are linear Rec.709 primaries with the D65 white (``"rec709"``, Blender's
default) and ACEScg (``"acescg"``, CAT02 to the ACES white).
"""
from __future__ import annotations

import warnings

import numpy as np

with warnings.catch_warnings():   # colour-science warns that matplotlib (plotting only) is absent
    warnings.simplefilter("ignore")
    import colour
from ..errors import ColourCorrectionError
from .spectra import quiet, white_xy

__all__ = ['WORKING_SPACES', 'xyz_to_working', 'working_to_xyz', 'delta_e_2000']

#: Working spaces: key → colour-science RGB colourspace. Blender's default scene-linear space is
#: linear Rec.709 (sRGB primaries, D65); ACEScg (AP1 primaries, ACES white) is the option.
WORKING_SPACES = {"rec709": "ITU-R BT.709", "acescg": "ACEScg"}


# --------------------------------------------------------------------------- working space
def _space(space: str):
    if space not in WORKING_SPACES:
        raise ColourCorrectionError(f"unknown working space {space!r}; choose one of {', '.join(WORKING_SPACES)}")
    return colour.RGB_COLOURSPACES[WORKING_SPACES[space]]


def xyz_to_working(xyz, space="rec709") -> np.ndarray:
    """Scene-linear working-space RGB (..., 3) of D65-relative XYZ (perfect white Y = 1).

    The source white is the perfect diffuser under D65 integrated on :data:`SHAPE`, so that it
    maps to (1, 1, 1) in Rec.709; ACEScg adapts it to the ACES white with CAT02."""
    with quiet():
        return colour.XYZ_to_RGB(np.asarray(xyz, dtype=np.float64), _space(space), illuminant=white_xy("D65"),
                                 chromatic_adaptation_transform="CAT02", apply_cctf_encoding=False)


def working_to_xyz(rgb, space="rec709") -> np.ndarray:
    """Inverse of :func:`xyz_to_working`: D65-relative XYZ (..., 3) of working-space RGB."""
    with quiet():
        return colour.RGB_to_XYZ(np.asarray(rgb, dtype=np.float64), _space(space), illuminant=white_xy("D65"),
                                 chromatic_adaptation_transform="CAT02", apply_cctf_decoding=False)


def delta_e_2000(xyz_a, xyz_b) -> np.ndarray:
    """CIE ΔE2000 between D65-relative XYZ arrays (..., 3) (L*a*b* relative to the D65 white)."""
    white = white_xy("D65")
    with quiet():
        return colour.delta_E(colour.XYZ_to_Lab(xyz_a, white), colour.XYZ_to_Lab(xyz_b, white), method="CIE 2000")
