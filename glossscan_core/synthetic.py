"""Synthetic sheets with known maps, and simulated scans of them by the forward model.

Surfaces are modelled on Gaussian distributions as in the paper's Figure 5. A simulated
scan renders each pass with :func:`glossscan_core.reflectance.render`, adds shot and read
noise, quantises like a scanner and writes a session folder (format v1) plus the true maps.
"""
import io
from dataclasses import dataclass
from pathlib import Path

import imagecodecs
import numpy as np
import tifffile

from .geometry import direction_from_angles, normals_from_gradients
from .imageio import atomic_write_bytes, write_exr
from .maps import MAP_FILES
from .reflectance import render
from .session import session_document, write_session
from .scanner import (
    CHART_LID_REFLECTANCE,
    FORWARD_MODEL_LID_ALBEDO,
    FORWARD_MODEL_SHEETS,
    GEOMETRIES,
    GONIO_ANGLES_DEG,
    ROTATE_AND_RESCAN,
    ROTATIONS,
    geometry_lights,
)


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


def synthetic_sheet(kind="bumps", size=(256, 256), dpi=300.0, sigma=0.1, k=0.2, seed=0):
    """The forward model's sheet ``kind`` ∈ ``scanner.FORWARD_MODEL_SHEETS``: true maps, σ (rad) and k given.

    flat: a plane; bump: one Gaussian bump; bumps: seven random bumps; print: the bumps under a
    checkerboard of dark blue ink (σ·0.6, k·0.5) on the paper (σ, k). Albedo (0.72, 0.62, 0.45)
    elsewhere; height in mm, 25.4/dpi mm a pixel.
    """
    if kind not in FORWARD_MODEL_SHEETS:
        raise ValueError(f"unknown sheet kind {kind!r}; choose one of {', '.join(FORWARD_MODEL_SHEETS)}")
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


def simulate_scan(maps, lights, bit_depth=16, exposure=0.5, read_noise=3e-4, shot_noise=2e-5, seed=0):
    """Render, add noise and quantise the passes: list of uint8/uint16 images (H, W, 3).

    A stored code is round(clip(exposure·v + noise) · (2^bits − 1)) for a true value v in
    docs/conventions.md units; the noise variance is read_noise² + shot_noise·(exposure·v).
    ``exposure`` < 1 leaves headroom for highlights, and is the pass's light intensity.
    """
    rng = np.random.default_rng(seed)
    out = []
    for direction in lights:
        v = exposure * render(maps.albedo, maps.normal, direction, maps.sigma, maps.k)
        out.append(quantise(v, bit_depth, read_noise, shot_noise, rng))
    return out


def quantise(v, bit_depth, read_noise, shot_noise, rng):
    """Add read and shot noise (variance read_noise² + shot_noise·v) to exposed values ``v`` and
    quantise to ``bit_depth`` (8 or 16) bits: round(clip(v + noise) · (2^bits − 1))."""
    top = (1 << bit_depth) - 1
    dtype = np.uint16 if bit_depth == 16 else np.uint8
    noisy = v + rng.standard_normal(v.shape, dtype=np.float32) * np.sqrt(read_noise**2 + shot_noise * np.maximum(v, 0))
    return np.round(np.clip(noisy, 0.0, 1.0) * top).astype(dtype)


def write_truth(maps, folder):
    """True maps as float32 EXR under the map set's names (glossscan_core.maps.MAP_FILES), so that
    MapSet.read reads them: albedo, normal, height (mm), roughness σ (rad), specular k; ZIP, no
    attributes (unlike a reconstructed map set)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for key in ("albedo", "normal", "height", "sigma", "k"):
        write_exr(folder / MAP_FILES[key].file, getattr(maps, key))


def write_synthetic_session(maps, folder, geometry="three-light", bit_depth=16, exposure=0.5, seed=0,
                            file_format="png", truth=True, **noise):
    """Simulate a scan of ``maps`` under ``geometry`` and write a session folder (format v1).

    Passes are written as 8/16-bit PNG or TIFF (``file_format``), each atomically, then
    session.json; the true maps go to ``folder/truth`` unless ``truth`` is False. Returns the folder.
    """
    if geometry == ROTATE_AND_RESCAN:
        return write_rotated_session(maps, folder, bit_depth=bit_depth, exposure=exposure, seed=seed,
                                     file_format=file_format, truth=truth, **noise)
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
    write_session(folder, session_document(
        maps.dpi, device={"backend": "forward-model simulator", "geometry": geometry, "bit_depth": bit_depth},
        passes=passes, metadata={"seed": seed, **({"truth": "truth/"} if truth else {})}))
    return folder


def _write_scan(path, image, file_format):
    """An integer scan as PNG (imagecodecs) or uncompressed TIFF (tifffile), atomically."""
    if file_format == "tiff":
        buf = io.BytesIO()
        tifffile.imwrite(buf, image, photometric="rgb")
        atomic_write_bytes(path, buf.getvalue())
    else:
        atomic_write_bytes(path, imagecodecs.png_encode(image, level=3))


def on_platen(maps, margin_px, lid_albedo=FORWARD_MODEL_LID_ALBEDO, edge_blur_px=0.7):
    """The sheet ``maps`` with a margin of ``margin_px`` of matte, flat platen lid around it.

    The sheet's edge is blurred by a Gaussian of ``edge_blur_px`` (a scanner's optics and sensor
    do so; a pixel-sharp step is aliased, and resampling it moves the edge by up to ≈ 0.15 px,
    measured, which would hide sub-pixel registration errors).
    """
    from scipy import ndimage
    m = int(margin_px)
    pad2 = ((m, m), (m, m))
    inside = ndimage.gaussian_filter(np.pad(np.ones(maps.height.shape, np.float32), pad2), edge_blur_px)[..., None]
    albedo = lid_albedo + (np.pad(maps.albedo, pad2 + ((0, 0),), mode="edge") - lid_albedo) * inside
    normal = np.pad(maps.normal, pad2 + ((0, 0),))
    normal[:m, ..., 2] = normal[-m:, ..., 2] = 1.0
    normal[:, :m, 2] = normal[:, -m:, 2] = 1.0
    return SheetMaps(albedo, normal, np.pad(maps.height, pad2), np.pad(maps.sigma, pad2, constant_values=float(maps.sigma.mean())),
                     np.pad(maps.k, pad2, constant_values=0.0), maps.dpi)


def sheet_mask(shape, margin_px):
    """(H, W) bool: True on the sheet, False on the platen-lid margin of :func:`on_platen`."""
    mask = np.zeros(shape, bool)
    mask[margin_px:shape[0] - margin_px, margin_px:shape[1] - margin_px] = True
    return mask


def default_placements(seed=0, scale_error=0.005, max_shift_px=3.0, max_angle_deg=0.15):
    """Where the sheet lay on the platen for each turn after the first: {rotation: Affine}, from ``seed``.

    Sub-pixel shifts up to ``max_shift_px``, a small rotation, and a carriage scale error of
    ``scale_error`` along the scan (the scanner's rows, which after the turn-back are the sheet's
    rows for 0/180° and its columns for 90/270°).
    """
    from .registration import Affine
    rng = np.random.default_rng(seed + 7919)
    out = {}
    for r in ROTATIONS[1:]:
        sr, sc = (1.0 + scale_error, 1.0) if r % 180 == 0 else (1.0, 1.0 + scale_error)
        out[r] = Affine(*rng.uniform(-max_shift_px, max_shift_px, 2), float(rng.uniform(-max_angle_deg, max_angle_deg)), sr, sc)
    return out


def simulate_rotated_pass(maps, scanner_direction, rotation_deg, placement=None, exposure=0.5, bit_depth=16,
                          read_noise=3e-4, shot_noise=2e-5, rng=None):
    """One pass of the sheet turned by ``rotation_deg`` on the platen, as the scanner's file shows it.

    The sheet is rendered under the light seen in its own frame, R_z(−rotation)·s; the image is then
    resampled by ``placement`` (a registration.Affine from sheet pixels to the turned-back scan: shift,
    small rotation, scale error; bicubic, platen lid beyond the edges), turned by ``rotation_deg``
    with np.rot90 and noised/quantised like :func:`simulate_scan`. The small placement angle is not
    applied to the normals (an error of at most that angle, ≤ 0.15° by default).
    """
    from .registration import rotate_direction
    rng = np.random.default_rng(0) if rng is None else rng
    v = exposure * render(maps.albedo, maps.normal, rotate_direction(scanner_direction, -rotation_deg), maps.sigma, maps.k)
    if placement is not None:
        v = place(v, placement)
    image = quantise(v, bit_depth, read_noise, shot_noise, rng)
    return np.ascontiguousarray(np.rot90(image, rotation_deg // 90, axes=(0, 1)))


def place(image, placement):
    """(H, W, C) ``image`` of the sheet as a scan shows it with the sheet at ``placement`` (a
    registration.Affine from sheet pixels to scan pixels): the inverse warp, bicubic, edges extended."""
    inverse = _inverse_affine(placement)
    return np.stack([_warp_nearest_edge(image[..., c], inverse) for c in range(image.shape[2])], axis=-1)


def _inverse_affine(a):
    """The inverse of p' = c + A·(p − c) + t: p = c + A⁻¹·(p' − c) − A⁻¹·t."""
    m = np.linalg.inv(a.matrix())
    return _MatrixAffine(m, -m @ np.array([a.shift_row, a.shift_col]))


class _MatrixAffine:
    def __init__(self, m, t):
        self.m, self.t = m, t

    def apply(self, points, centre):
        c = np.asarray(centre, np.float64)
        return c + (np.asarray(points, np.float64) - c) @ self.m.T + self.t


def _warp_nearest_edge(image, affine):
    from scipy import ndimage
    h, w = image.shape
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    p = affine.apply(np.stack([rr, cc], -1), (np.array([h, w]) - 1) / 2.0)
    return ndimage.map_coordinates(image, [p[..., 0], p[..., 1]], order=3, mode="nearest").astype(np.float32)


def write_rotated_session(maps, folder, placements=None, lamp=(45.0, -90.0), bit_depth=16, exposure=0.5, seed=0,
                          file_format="png", truth=True, **noise):
    """A rotate-and-rescan session of ``maps`` (already :func:`on_platen`): the lamp pass at every
    rotation of ROTATIONS (placement errors from :func:`default_placements` unless given), then the
    reflector pass unturned. Passes carry ``rotation_deg`` and their lights in the scanner frame."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    placements = default_placements(seed) if placements is None else placements
    rng = np.random.default_rng(seed)
    lamp_dir = direction_from_angles(*lamp)
    passes = []
    for i, r in enumerate(ROTATIONS, start=1):
        image = simulate_rotated_pass(maps, lamp_dir, r, placements.get(r), exposure, bit_depth, rng=rng, **noise)
        name = f"pass_{i:02d}.{'tif' if file_format == 'tiff' else 'png'}"
        _write_scan(folder / name, image, file_format)
        passes.append({"file": name, "role": "diffuse", "rotation_deg": r,
                       "light": {"direction": [round(float(c), 9) for c in lamp_dir], "name": f"lamp 45°, sheet turned {r}°",
                                 "intensity": exposure}})
    _, e, a, label = GEOMETRIES["one-lamp"][1]
    reflector = direction_from_angles(e, a)
    image = simulate_rotated_pass(maps, reflector, 0, None, exposure, bit_depth, rng=rng, **noise)
    name = f"pass_{len(ROTATIONS) + 1:02d}.{'tif' if file_format == 'tiff' else 'png'}"
    _write_scan(folder / name, image, file_format)
    passes.append({"file": name, "role": "specular",
                   "light": {"direction": [round(float(c), 9) for c in reflector], "name": label, "intensity": exposure}})
    if truth:
        write_truth(maps, folder / "truth")
    write_session(folder, session_document(
        maps.dpi, device={"backend": "forward-model simulator", "geometry": ROTATE_AND_RESCAN, "bit_depth": bit_depth},
        passes=passes,
        metadata={"seed": seed, "placements": {str(r): a.as_dict() for r, a in placements.items()},
                  **({"truth": "truth/"} if truth else {})}))
    return folder


# --------------------------------------------------------------------------- colour chart scans
#: Lamps of the simulated multi-band scanner (colour-science spectra): the scanner's white LED,
#: a halogen (CIE A) lamp and an RGB LED lamp; with an RGB sensor, 3 passes give 9 bands.
CHART_LAMPS = ("LED-B3", "A", "3-LED-1 (457/540/605)")
CHART_SENSOR = "Nikon 5100 (NPL)"
#: Spectrally flat reflectance of the chart's black card (the white lid's: scanner.CHART_LID_REFLECTANCE).
CHART_CARD_REFLECTANCE = 0.04


def simulate_chart(chart="BabelColor Average", dpi=30.0, lamps=CHART_LAMPS[:1], sensor=CHART_SENSOR,
                   angle_deg=2.0, offset_mm=(0.0, 0.0), margin_mm=15.0, bit_depth=16, exposure=0.8,
                   read_noise=3e-4, shot_noise=2e-5, blur_px=0.5, seed=0, layout=None):
    """Scan of a colour chart on a white lid: one uint image (H, W, C) per lamp.

    ``chart``: a ColorChecker of colour-science (name) or reflectances (patches, n) on 5 nm
    (``spectral.FINE_SHAPE``) for ``layout``'s patches.

    Every pixel's spectral reflectance (the chart's reference spectra from colour-science, the
    black card, the lid) is integrated on 5 nm against each channel's effective response
    ``lamp·sensor`` (normalised so a perfect white reads 1, as after white calibration), times
    ``exposure`` and the lamp's cosine factor s_z (lamp at 45°), with 3×3 supersampled edges, a
    Gaussian blur of ``blur_px`` (scanner optics), noise and quantisation as :func:`quantise`.
    The card is turned by ``angle_deg`` and moved by ``offset_mm`` from the image centre.

    Returns (images, corners): corners (4, 2) are the true (x, y) pixel centres of the corner
    patches in :func:`glossscan_core.colorimetry.chart.patch_centres` order.
    """
    from scipy import ndimage

    from .colorimetry.chart import COLORCHECKER_CLASSIC
    from .colorimetry.spectra import FINE_SHAPE, band_response, reflectance_set
    layout = layout or COLORCHECKER_CLASSIC
    patches = reflectance_set(chart, FINE_SHAPE)[1] if isinstance(chart, str) else np.asarray(chart, np.float64)
    if patches.shape != (layout.patches, len(FINE_SHAPE.wavelengths)):
        raise ValueError(f"chart reflectances must be ({layout.patches}, {len(FINE_SHAPE.wavelengths)}) on "
                         f"{FINE_SHAPE}, got {patches.shape}")
    n = len(FINE_SHAPE.wavelengths)
    materials = np.vstack([np.full((1, n), CHART_LID_REFLECTANCE), np.full((1, n), CHART_CARD_REFLECTANCE), patches])
    card_w, card_h = layout.card_mm
    width_mm, height_mm = card_w + 2 * margin_mm, card_h + 2 * margin_mm
    pitch = 25.4 / dpi
    h, w = int(round(height_mm / pitch)), int(round(width_mm / pitch))
    ss = 3
    yy, xx = (np.mgrid[0:h * ss, 0:w * ss].astype(np.float64) + 0.5) / ss * pitch   # mm, image frame
    a = np.radians(angle_deg)
    cx, cy = width_mm / 2 + offset_mm[0], height_mm / 2 + offset_mm[1]
    # image mm -> card mm (card centre at (cx, cy), turned by +angle counter-clockwise on screen)
    dx, dy = xx - cx, yy - cy
    u = np.cos(a) * dx - np.sin(a) * dy + card_w / 2
    v = np.sin(a) * dx + np.cos(a) * dy + card_h / 2
    label = np.zeros(u.shape, np.int32)
    label[(u >= 0) & (u < card_w) & (v >= 0) & (v < card_h)] = 1
    centres = layout.centres_mm()
    for i, (px, py) in enumerate(centres):
        label[(np.abs(u - px) < layout.patch_mm / 2) & (np.abs(v - py) < layout.patch_mm / 2)] = 2 + i
    light_z = float(direction_from_angles(45.0, -90.0)[2])
    rng = np.random.default_rng(seed)
    images = []
    for lamp in lamps:
        values = materials @ band_response(sensor, lamp, shape=FINE_SHAPE).T            # (M, C)
        img = values[label].reshape(h, ss, w, ss, -1).mean(axis=(1, 3))
        if blur_px > 0:
            img = ndimage.gaussian_filter(img, (blur_px, blur_px, 0))
        images.append(quantise((exposure * light_z * img).astype(np.float32), bit_depth, read_noise, shot_noise, rng))
    # card mm -> image px of the corner patches
    ids = [0, layout.cols - 1, layout.patches - 1, layout.patches - layout.cols]
    pu, pv = centres[ids, 0] - card_w / 2, centres[ids, 1] - card_h / 2
    x = (np.cos(a) * pu + np.sin(a) * pv + cx) / pitch - 0.5
    y = (-np.sin(a) * pu + np.cos(a) * pv + cy) / pitch - 0.5
    return images, np.stack([x, y], axis=1)


def write_chart_session(folder, chart="BabelColor Average", dpi=30.0, lamps=CHART_LAMPS[:1],
                        sensor=CHART_SENSOR, exposure=0.8, seed=0, **kwargs):
    """Write a simulated scan of a colour chart (:func:`simulate_chart`) as a session folder (v1).

    One diffuse pass per lamp (lamp at 45° on the −y side), each with ``band`` information
    (sensor and lamp) for multi-band estimation; the true corner-patch centres and the chart go to
    ``metadata.chart``. Returns the folder.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    images, corners = simulate_chart(chart, dpi, lamps, sensor, exposure=exposure, seed=seed, **kwargs)
    direction = direction_from_angles(45.0, -90.0)
    passes = []
    for i, (lamp, image) in enumerate(zip(lamps, images), start=1):
        name = f"chart_{i:02d}.png"
        _write_scan(folder / name, image, "png")
        passes.append({"file": name, "role": "diffuse",
                       "light": {"direction": [round(float(c), 9) for c in direction], "name": f"lamp 45° ({lamp})",
                                 "intensity": exposure},
                       "band": {"name": lamp, "sensor": sensor, "lamp": lamp}})
    write_session(folder, session_document(
        dpi, device={"backend": "forward-model simulator", "kind": "colour chart", "sensor": sensor},
        passes=passes,
        metadata={"seed": seed, "chart": {"reference": chart if isinstance(chart, str) else "custom",
                                          "corners_px": np.round(corners, 3).tolist(), "lamps": list(lamps)}}))
    return folder


# --------------------------------------------------------------------------- simulation study (§5)
def gaussian_sheet(size=(96, 96), dpi=300.0, variance_mm2=2.0, amplitude_mm=0.5, centres=((0.5, 0.5),),
                   sigma=0.2, k=0.3, albedo=(0.72, 0.62, 0.45)):
    """A sheet of Gaussian bumps as in the paper's Figure 5: uniform albedo and gloss.

    Each bump is ``amplitude_mm``·exp(−r²/(2·variance_mm2)) at a centre given as fractions (x, y) of
    the sheet; the variance (mm²) is the abscissa of the paper's Figure 6.
    """
    n = len(centres)
    height = gaussian_bumps(size, dpi, centres, [float(np.sqrt(variance_mm2))] * n, [amplitude_mm] * n)
    h, w = size
    alb = np.empty((h, w, 3), np.float32)
    alb[:] = np.asarray(albedo, np.float32)
    return SheetMaps(alb, normals_from_height(height, dpi), height.astype(np.float32),
                     np.full(size, sigma, np.float32), np.full(size, k, np.float32), float(dpi))


def gonio_lights(angles_deg=GONIO_ANGLES_DEG):
    """Lights in the y–z plane at ``angles_deg`` from the viewer (the paper's §6 series, −40…40° in 5° steps)."""
    a = np.radians(np.asarray(angles_deg, dtype=float))
    return np.stack([np.zeros_like(a), np.sin(a), np.cos(a)], axis=-1)
