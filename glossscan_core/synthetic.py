"""Synthetic sheets with known maps, and simulated scans of them by the forward model.

Surfaces are modelled on Gaussian distributions as in the paper's Figure 5. A simulated
scan renders each pass with :func:`glossscan_core.reflectance.render`, adds shot and read
noise, quantises like a scanner and writes a session folder (format v1) plus the true maps.
"""
import io
import json
from dataclasses import dataclass
from pathlib import Path

import imagecodecs
import numpy as np
import tifffile

from .geometry import direction_from_angles, normals_from_gradients
from .imageio import atomic_write_bytes, atomic_write_text, write_exr
from .reflectance import render


@dataclass
class SheetMaps:
    """True maps of a sheet: albedo (H, W, 3), normal (H, W, 3), height (H, W) mm, σ (H, W) rad, k (H, W)."""

    albedo: np.ndarray
    normal: np.ndarray
    height: np.ndarray
    sigma: np.ndarray
    k: np.ndarray
    dpi: float


def gaussian_bumps(shape, dpi, centres, widths_mm, amplitudes_mm):
    """Height (mm) of a sum of isotropic Gaussian bumps; centres as fractions (x, y) of the sheet."""
    h, w = shape
    pitch = 25.4 / dpi
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * pitch
    z = np.zeros(shape, np.float32)
    for (cx, cy), s, a in zip(centres, widths_mm, amplitudes_mm):
        z += a * np.exp(-((xx - cx * w * pitch) ** 2 + (yy - cy * h * pitch) ** 2) / (2 * s * s))
    return z


def normals_from_height(height, dpi):
    """Unit normals (H, W, 3) of a height map (mm) in the sheet frame (y up the image)."""
    pitch = 25.4 / dpi
    dz_drow, dz_dcol = np.gradient(height.astype(np.float64), pitch)
    return normals_from_gradients(dz_dcol, -dz_drow)


SHEET_KINDS = ("flat", "bump", "bumps", "print")


def synthetic_sheet(kind="bumps", size=(256, 256), dpi=300.0, sigma=0.1, k=0.2, seed=0):
    """A synthetic sheet of ``kind`` ∈ SHEET_KINDS with uniform or two-region albedo and gloss.

    flat: a plane; bump: one Gaussian bump; bumps: several random bumps; print: bumps under a
    two-material print (a matte-ish dark ink on a glossier paper, regions of different σ, k).
    """
    if kind not in SHEET_KINDS:
        raise ValueError(f"unknown sheet kind {kind!r}; choose one of {', '.join(SHEET_KINDS)}")
    h, w = size
    rng = np.random.default_rng(seed)
    extent = min(h, w) * 25.4 / dpi           # mm
    if kind == "flat":
        height = np.zeros(size, np.float32)
    elif kind == "bump":
        height = gaussian_bumps(size, dpi, [(0.5, 0.5)], [0.15 * extent], [0.12 * extent])
    else:
        n = 7
        centres = rng.uniform(0.15, 0.85, (n, 2))
        widths = rng.uniform(0.05, 0.12, n) * extent
        amps = rng.uniform(0.4, 1.0, n) * widths * rng.choice([-1, 1], n)
        height = gaussian_bumps(size, dpi, centres, widths, amps)
    albedo = np.empty((h, w, 3), np.float32)
    albedo[:] = np.array([0.72, 0.62, 0.45], np.float32)
    sig = np.full(size, sigma, np.float32)
    kk = np.full(size, k, np.float32)
    if kind == "print":
        yy, xx = np.mgrid[0:h, 0:w]
        ink = ((xx // max(w // 6, 1)) + (yy // max(h // 6, 1))) % 2 == 0
        albedo[ink] = np.array([0.12, 0.25, 0.55], np.float32)
        sig[ink] = 0.6 * sigma
        kk[ink] = 0.5 * k
    return SheetMaps(albedo, normals_from_height(height, dpi), height.astype(np.float32), sig, kk, float(dpi))


#: Scanner geometries of the paper's Figure 1, as (role, elevation°, azimuth°, name).
#: Azimuth −90° is the −y side (DESIGN.md §3). The reflector sits 0−δ° with δ = 5°.
REFLECTOR_DELTA_DEG = 5.0
GEOMETRIES = {
    "one-lamp": [("diffuse", 45.0, -90.0, "lamp 45°"),
                 ("specular", 90.0 - REFLECTOR_DELTA_DEG, -90.0, "reflector 0−δ°")],
    "two-lamp": [("diffuse", 45.0, -90.0, "lamp +45°"), ("diffuse", 45.0, 90.0, "lamp −45°"),
                 ("specular", 90.0 - REFLECTOR_DELTA_DEG, -90.0, "reflector 0−δ°")],
    "three-light": [("diffuse", 45.0, -90.0, "point light 1"), ("diffuse", 45.0, 30.0, "point light 2"),
                    ("diffuse", 45.0, 150.0, "point light 3"),
                    ("specular", 90.0 - REFLECTOR_DELTA_DEG, -90.0, "reflector 0−δ°")],
}


def geometry_lights(name):
    """[(role, direction (3,), name)] of a scanner geometry in GEOMETRIES."""
    if name not in GEOMETRIES:
        raise ValueError(f"unknown scanner geometry {name!r}; choose one of {', '.join(GEOMETRIES)}")
    return [(role, direction_from_angles(e, a), label) for role, e, a, label in GEOMETRIES[name]]


def simulate_scan(maps, lights, bit_depth=16, exposure=0.5, read_noise=3e-4, shot_noise=2e-5, seed=0):
    """Render, add noise and quantise the passes: list of uint8/uint16 images (H, W, 3).

    A stored code is round(clip(exposure·v + noise) · (2^bits − 1)) for a true value v in
    DESIGN.md §3 units; the noise variance is read_noise² + shot_noise·(exposure·v).
    ``exposure`` < 1 leaves headroom for highlights, and is the pass's light intensity.
    """
    rng = np.random.default_rng(seed)
    top = (1 << bit_depth) - 1
    dtype = np.uint16 if bit_depth == 16 else np.uint8
    out = []
    for direction in lights:
        v = exposure * render(maps.albedo, maps.normal, direction, maps.sigma, maps.k)
        noisy = v + rng.standard_normal(v.shape, dtype=np.float32) * np.sqrt(read_noise**2 + shot_noise * v)
        out.append(np.round(np.clip(noisy, 0.0, 1.0) * top).astype(dtype))
    return out


def write_truth(maps, folder):
    """True maps as float EXR: albedo, normal, height (mm), roughness σ (rad), specular k."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_exr(folder / "albedo.exr", maps.albedo)
    write_exr(folder / "normal.exr", maps.normal)
    write_exr(folder / "height.exr", maps.height)
    write_exr(folder / "roughness.exr", maps.sigma)
    write_exr(folder / "specular.exr", maps.k)


def write_synthetic_session(maps, folder, geometry="three-light", bit_depth=16, exposure=0.5, seed=0,
                            file_format="png", truth=True, **noise):
    """Simulate a scan of ``maps`` under ``geometry`` and write a session folder (format v1).

    Passes are written as 8/16-bit PNG or TIFF (``file_format``), each atomically, then
    session.json; the true maps go to ``folder/truth`` unless ``truth`` is False. Returns the folder.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lights = geometry_lights(geometry)
    images = simulate_scan(maps, [d for _, d, _ in lights], bit_depth, exposure, seed=seed, **noise)
    passes = []
    for i, ((role, direction, label), image) in enumerate(zip(lights, images), start=1):
        name = f"pass_{i:02d}.{'tif' if file_format == 'tiff' else 'png'}"
        _write_scan(folder / name, image, file_format)
        passes.append({"file": name, "role": role,
                       "light": {"direction": [round(float(c), 9) for c in direction], "name": label,
                                 "intensity": exposure}})
    if truth:
        write_truth(maps, folder / "truth")
    document = {"format": "glossscan-session", "version": 1, "dpi": maps.dpi,
                "device": {"backend": "forward-model simulator", "geometry": geometry, "bit_depth": bit_depth},
                "passes": passes, "metadata": {"seed": seed, **({"truth": "truth/"} if truth else {})}}
    atomic_write_text(folder / "session.json", json.dumps(document, indent=2) + "\n")
    return folder


def _write_scan(path, image, file_format):
    """An integer scan as PNG (imagecodecs) or uncompressed TIFF (tifffile), atomically."""
    if file_format == "tiff":
        buf = io.BytesIO()
        tifffile.imwrite(buf, image, photometric="rgb")
        atomic_write_bytes(path, buf.getvalue())
    else:
        atomic_write_bytes(path, imagecodecs.png_encode(image, level=3))
