"""Relighting a map set under new directional lights with the forward model."""
import numpy as np

from .geometry import direction_from_angles
from .errors import MapSetError
from .maps import MapSet
from .reflectance import render

#: the maps the forward model needs.
RELIGHT_MAPS = ("albedo", "normal", "sigma", "k")


def load_maps(maps_dir):
    """(albedo (H, W, C), normal (H, W, 3), σ (H, W) rad, k (H, W)) float32 of a map set folder,
    σ and k None without gloss maps: :meth:`MapSet.read` of :data:`RELIGHT_MAPS` (which refuses
    maps of different sizes, wrong channel counts and non-finite values with a MapSetError)."""
    m = MapSet.read(maps_dir, RELIGHT_MAPS)
    return m.albedo, m.normal, m.sigma, m.k


def check_maps(albedo, normal, sigma=None, k=None):
    """Raise MapSetError unless albedo is (H, W, C) with C = 1 or 3, normal (H, W, 3), σ and k both
    None or both (H, W), every value finite."""
    shapes = {"albedo": np.shape(albedo), "normal": np.shape(normal)}
    if (sigma is None) != (k is None):
        raise MapSetError("σ and k go together: give both maps or neither")
    if sigma is not None:
        shapes.update(sigma=np.shape(sigma), k=np.shape(k))
    wanted = {"albedo": (3,), "normal": (3,), "sigma": (2,), "k": (2,)}
    for key, shape in shapes.items():
        if len(shape) != wanted[key][0] or (key == "albedo" and shape[2] not in (1, 3)) or \
                (key == "normal" and shape[2] != 3):
            form = {"albedo": "(H, W, 1 or 3)", "normal": "(H, W, 3)"}.get(key, "(H, W)")
            raise MapSetError(f"the {key} map has shape {shape}, not {form}; give the maps of one map set")
    size = shapes["albedo"][:2]
    for key, shape in shapes.items():
        if shape[:2] != size:
            raise MapSetError(f"the {key} map is {shape[1]} × {shape[0]} px but the albedo is {size[1]} × "
                              f"{size[0]} px (width × height); the maps of one map set have one size")
    for key, array in zip(("albedo", "normal", "sigma", "k"), (albedo, normal, sigma, k)):
        if array is not None and not np.isfinite(array).all():
            raise MapSetError(f"the {key} map holds non-finite values (NaN or infinite); reconstruct the session again")


def relight(albedo, normal, sigma, k, elevation_deg, azimuth_deg, intensity=1.0):
    """Linear image (H, W, C) of the sheet under a directional light at the given angles
    (elevation above the sheet and azimuth, degrees); the maps as :func:`check_maps` wants them."""
    check_maps(albedo, normal, sigma, k)
    return render(albedo, normal, direction_from_angles(elevation_deg, azimuth_deg), sigma, k, intensity)


def to_display(linear):
    """Linear values to sRGB-encoded [0, 1] for a preview PNG."""
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)
