"""The sheets the Cycles scanner renders, and the bpy-free half of what it measures.

A :class:`SheetSpec` is a height field (mm), a linear albedo and a label map into gloss
materials (:class:`GlossMaterial`: the σ (rad) and k of the simplified Torrance–Sparrow lobe,
paper §3.3 eq. 1, that the material is designed for). :func:`make_sheet` builds the catalogue's
Cycles kinds (``scanner.CYCLES_SHEETS``) and :func:`on_platen` lays one on the lid's backing.

``render_scripts/cycles_scanner.py`` turns a spec into a mesh (:func:`sheet_grid`) and a material
and renders it in Cycles. What it renders comes back here: the goniometric σ, k of each material
(:func:`gonio_result`, the paper's ground truth, §6), the true maps (:func:`true_maps`), and the
scanner's codes (:func:`scanner_codes`). Lengths are mm unless a name says m.
"""
import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from .errors import SimulatorError
from .gloss.fit import fit_region
from .reflectance import MATTE_SIGMA, lobe
from .scanner import CYCLES_LID_ALBEDO, CYCLES_SHEETS, GONIO_ANGLES_DEG
from .synthetic import SheetMaps, gaussian_bumps, normals_from_height


# --------------------------------------------------------------------------- sheets
@dataclass
class GlossMaterial:
    """One gloss material: the simplified Torrance–Sparrow σ (rad) and k (pixel units) it is made for."""

    name: str
    sigma: float
    k: float


@dataclass
class SheetSpec:
    """A sheet to render: height (H, W) mm, albedo (H, W, 3) linear, labels (H, W) int32 into ``materials``.

    ``sheet_mask`` (H, W) bool marks the sheet where it lies on the lid (:func:`on_platen`); None
    where it fills the frame.
    """

    kind: str
    height: np.ndarray
    albedo: np.ndarray
    labels: np.ndarray
    materials: list
    dpi: float
    sheet_mask: np.ndarray | None = None

    def mean_albedo(self, index):
        """Mean albedo (3,) over the pixels of material ``index``."""
        return self.albedo[self.labels == index].mean(axis=0)

    def design_gloss(self):
        """(σ, k) per pixel (H, W) float64: the designed values of each pixel's material."""
        return (np.array([m.sigma for m in self.materials])[self.labels],
                np.array([m.k for m in self.materials])[self.labels])


def flat_sheet(kind, shape, albedo, material, dpi):
    """A plane of one ``material`` and uniform ``albedo`` (3,) over ``shape`` (H, W) px."""
    h, w = shape
    return SheetSpec(kind, np.zeros((h, w), np.float32),
                     np.broadcast_to(np.asarray(albedo, np.float32), (h, w, 3)).copy(),
                     np.zeros((h, w), np.int32), [material], float(dpi))


def _smooth_noise(rng, shape, scale_px):
    """Zero-mean, unit-std smooth random field with correlation length ``scale_px``."""
    f = gaussian_filter(rng.standard_normal(shape), scale_px, mode="wrap")
    return (f - f.mean()) / max(f.std(), 1e-12)


def _blocks_mask(rng, shape, n, min_px, max_px):
    """Union of ``n`` random axis-aligned rectangles (a stand-in for printed/embossed glyphs)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    mask = np.zeros(shape, bool)
    for _ in range(n):
        bh, bw = rng.integers(min_px, max_px, 2)
        y0, x0 = rng.integers(0, h - bh), rng.integers(0, w - bw)
        mask |= (yy >= y0) & (yy < y0 + bh) & (xx >= x0) & (xx < x0 + bw)
    return mask


def _fibres(rng, shape, n, length_px, width_px):
    """Height (unit peak) of ``n`` straight fibres of random orientation, rasterised and blurred."""
    h, w = shape
    acc = np.zeros(shape, np.float64)
    t = np.linspace(0.0, 1.0, 4 * int(length_px[1]))
    centres = rng.uniform(0, 1, (n, 2)) * (h, w)
    angles = rng.uniform(0, np.pi, n)
    lengths = rng.uniform(*length_px, n)
    ys = centres[:, :1] + (t - 0.5) * (lengths * np.sin(angles))[:, None]
    xs = centres[:, 1:] + (t - 0.5) * (lengths * np.cos(angles))[:, None]
    ok = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
    np.add.at(acc, (ys[ok].astype(int), xs[ok].astype(int)), 1.0)
    acc = gaussian_filter(np.minimum(acc, 4.0), width_px)
    return acc / max(acc.max(), 1e-12)


def make_sheet(kind="bumps", size=256, dpi=300.0, seed=0):
    """The Cycles sheet ``kind`` ∈ ``scanner.CYCLES_SHEETS``, ``size`` px square at ``dpi``: a :class:`SheetSpec`.

    flat: a plane; bump: one Gaussian bump under a smooth colour gradient; bumps: seven random
    Gaussian bumps, uniform colour and gloss (the paper's Figure 5); emboss: raised glyph-like
    blocks (0.06 mm), cream card; crumple: creased paper (folds of random direction, no overall
    tilt); print: two materials (glossy blue ink blocks on matte paper) on a gently bumped sheet;
    gold: a uniform gold-sticker-like foil with a hammered relief; fibre: matte paper fibres.
    """
    if kind not in CYCLES_SHEETS:
        raise SimulatorError(f"unknown sheet kind {kind!r}; choose one of {', '.join(CYCLES_SHEETS)}")
    rng = np.random.default_rng(seed)
    shape = (int(size), int(size))
    h, w = shape
    pitch = 25.4 / dpi
    extent = size * pitch                                  # mm
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    labels = np.zeros(shape, np.int32)
    albedo = np.empty((h, w, 3), np.float32)
    if kind == "flat":
        height = np.zeros(shape)
        albedo[:] = (0.7, 0.6, 0.5)
        materials = [GlossMaterial("flat", 0.12, 0.25)]
    elif kind == "bump":
        height = gaussian_bumps(shape, dpi, [(0.5, 0.5)], [0.15 * extent], [0.12 * extent])
        u, v = xx / w, yy / h                             # under a smooth colour gradient
        albedo[..., 0], albedo[..., 1], albedo[..., 2] = 0.55 + 0.25 * u, 0.45 + 0.2 * v, 0.35 + 0.15 * (1 - u)
        materials = [GlossMaterial("photo paper", 0.12, 0.25)]
    elif kind == "bumps":
        n = 7
        centres = rng.uniform(0.15, 0.85, (n, 2))
        widths = rng.uniform(0.05, 0.12, n) * extent
        amps = rng.uniform(0.4, 1.0, n) * widths * rng.choice([-1, 1], n)
        height = gaussian_bumps(shape, dpi, centres, widths, amps)
        albedo[:] = (0.72, 0.62, 0.45)                    # uniform, as the paper's Figure 5 objects
        materials = [GlossMaterial("photo paper", 0.12, 0.25)]
    elif kind == "emboss":
        mask = _blocks_mask(rng, shape, 9, size // 12, size // 4)
        height = 0.06 * gaussian_filter(mask.astype(np.float64), 1.5)
        albedo[:] = (0.80, 0.74, 0.60)
        albedo *= (1.0 + 0.03 * _smooth_noise(rng, shape, 6.0))[..., None]
        materials = [GlossMaterial("card", 0.20, 0.10)]
    elif kind == "crumple":
        height = np.zeros(shape)
        for _ in range(9):
            a = rng.uniform(0, np.pi)
            d = (xx - rng.uniform(0, w)) * np.cos(a) + (yy - rng.uniform(0, h)) * np.sin(a)   # px
            slope = np.tan(np.radians(rng.uniform(4.0, 10.0))) * rng.choice([-1, 1])
            height += slope * pitch * np.sqrt(d * d + 4.0)                                  # a soft fold
        height = gaussian_filter(height, 1.0)
        height -= np.polyval(np.polyfit(xx.ravel(), height.ravel(), 1), xx)                # no overall tilt
        albedo[:] = (0.86, 0.86, 0.84)
        materials = [GlossMaterial("paper", 0.25, 0.06)]
    elif kind == "print":
        n = 6
        centres = rng.uniform(0.15, 0.85, (n, 2))
        widths = rng.uniform(0.08, 0.15, n) * extent
        amps = rng.uniform(0.2, 0.4, n) * widths * rng.choice([-1, 1], n)
        height = gaussian_bumps(shape, dpi, centres, widths, amps)
        ink = _blocks_mask(rng, shape, 10, size // 10, size // 3)
        labels[ink] = 1
        albedo[:] = (0.82, 0.80, 0.74)
        albedo[ink] = (0.10, 0.22, 0.55)
        materials = [GlossMaterial("matte paper", 0.30, 0.05), GlossMaterial("glossy ink", 0.08, 0.30)]
    elif kind == "gold":
        n = 40
        centres = rng.uniform(0.0, 1.0, (n, 2))
        widths = rng.uniform(0.02, 0.05, n) * extent
        amps = rng.uniform(0.15, 0.3, n) * widths * rng.choice([-1, 1], n)
        height = gaussian_bumps(shape, dpi, centres, widths, amps)
        albedo[:] = (0.30, 0.20, 0.05)
        materials = [GlossMaterial("gold foil", 0.22, 0.45)]
    else:  # fibre
        height = 0.012 * _fibres(rng, shape, 220, (size / 8, size / 3), 1.2)
        height += 0.004 * _smooth_noise(rng, shape, 3.0)
        albedo[:] = (0.88, 0.87, 0.82)
        albedo *= (1.0 - 0.06 * _fibres(rng, shape, 120, (size / 10, size / 4), 0.8))[..., None]
        materials = [GlossMaterial("fibre paper", 0.35, 0.03)]
    return SheetSpec(kind, height.astype(np.float32), np.clip(albedo, 0, 1).astype(np.float32), labels,
                     materials, float(dpi))


def on_platen(spec, margin_px, thickness_mm=0.1, lid_albedo=CYCLES_LID_ALBEDO):
    """The sheet lying on the platen with ``margin_px`` of the lid's matte backing around it.

    The sheet rests on the backing: its lowest point stands ``thickness_mm`` above it, so its cut
    edges show (shading and cast shadows), the features a rotate-and-rescan registration can use.
    (A relief laid at its own zero sinks into the backing where its heights are negative, and the
    backing's rim then shadows the sheet's edges: measured on a Cycles gold crumple of 6.3 mm relief
    scanned by rotate-and-rescan, 7.6° mean normal error, 35° within 3 px of the outline; resting on
    the backing, 0.36°.) The backing
    (``scanner.CYCLES_LID_ALBEDO``) is one more material, matte (k = 0); ``sheet_mask`` marks
    the sheet's pixels. ``margin_px`` ≤ 0 returns ``spec`` itself.
    """
    m = int(margin_px)
    if m <= 0:
        return spec
    inside = np.pad(np.ones(spec.height.shape, bool), m, constant_values=False)
    height = np.pad(spec.height - spec.height.min() + thickness_mm, m, constant_values=0.0)
    albedo = np.pad(spec.albedo, ((m, m), (m, m), (0, 0)))
    albedo[~inside] = lid_albedo
    labels = np.pad(spec.labels, m, constant_values=len(spec.materials))
    materials = [*spec.materials, GlossMaterial("lid backing", 0.5, 0.0)]
    return SheetSpec(spec.kind, height.astype(np.float32), albedo.astype(np.float32), labels.astype(np.int32),
                     materials, spec.dpi, inside)


#: pixels of edge-padded rim around the sheet mesh (covers camera shifts below RIM_PX − ½ px).
RIM_PX = 3


def sheet_grid(spec, pitch_m, rim_px=RIM_PX):
    """The sheet as a grid mesh, one vertex per pixel centre plus an edge-padded rim of ``rim_px``.

    Returns (vertices (V, 3) float32 in m, centred on the sheet, x right, y up the image, z the
    height; quads (F, 4) vertex indices, counter-clockwise seen from +z; uv (F·4, 2) float32 per
    loop, on texel centres, v up; normals (V, 3) float64, the sheet's analytic normals).
    """
    h, w = spec.height.shape
    zpad = np.pad(spec.height.astype(np.float64), rim_px, mode="edge") * 1e-3          # m
    npad = np.pad(normals_from_height(spec.height, spec.dpi), ((rim_px, rim_px), (rim_px, rim_px), (0, 0)),
                  mode="edge")
    rows, cols = np.mgrid[-rim_px:h + rim_px, -rim_px:w + rim_px]
    x = (cols + 0.5 - w / 2) * pitch_m
    y = (h / 2 - rows - 0.5) * pitch_m
    verts = np.stack([x, y, zpad], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(verts.shape[0]).reshape(h + 2 * rim_px, w + 2 * rim_px)
    # counter-clockwise seen from +z: (r, c) → (r+1, c) → (r+1, c+1) → (r, c+1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    u = (cols + 0.5) / w
    v = 1.0 - (rows + 0.5) / h
    uv = np.stack([u, v], -1).reshape(-1, 2)[quads.ravel()].astype(np.float32)
    return verts, quads, uv, npad.reshape(-1, 3).astype(np.float64)


# --------------------------------------------------------------------------- goniometric truth
#: light angles outside the fit where the fitted lobe is checked against Cycles: the scanner's 45°
#: lamps (α = 22.5°) lie just beyond the fit's α ≤ 20°.
GONIO_CHECK_DEG = (45, 50)


def gonio_angles():
    """Light angles (rad) of the goniometric renders: ``scanner.GONIO_ANGLES_DEG``, then GONIO_CHECK_DEG."""
    return np.radians(np.asarray(GONIO_ANGLES_DEG + GONIO_CHECK_DEG, dtype=np.float64))


def gonio_light(angle):
    """Direction toward a goniometer light ``angle`` rad from +z in the y–z plane (positive: −y side)."""
    return (0.0, -math.sin(angle), math.cos(angle))


def gonio_result(material, variant, albedo, full, black):
    """σ, k and the effective albedo of ``material`` from its goniometric renders (paper §6).

    ``full`` and ``black`` (angles, pixels, 3) float64: a flat patch lit from each of
    :func:`gonio_angles`, seen from +z, with albedo ``albedo`` and with albedo 0. ``black`` is
    the specular component alone (the lobe does not depend on the base colour); it is fitted with
    eq. (5), then refined in the intensity domain, by ``gloss.fit.fit_region`` (α = θ_l/2, θ = 0
    on a flat patch). (full − black)/cos θ_l is the effective albedo (mean over the angles; its
    spread is reported). Returns a dict: σ, k (refined), the line-fit σ, k, the designed values,
    the albedos, the angles and the measured specular values, and ``check``: at
    GONIO_CHECK_DEG, outside the fit, the rendered lobe, eq. (1) with the fitted σ, k, and their ratio.
    """
    angles = gonio_angles()
    fitted = len(GONIO_ANGLES_DEG)
    check = black[fitted:].mean(axis=(1, 2))
    full, black = full[:fitted], black[:fitted]
    angles = angles[:fitted]
    specular = black.mean(axis=2)                                   # (angles, pixels), white lobe
    alpha = np.broadcast_to((np.abs(angles) / 2.0)[:, None], specular.shape)   # flat: α = θ_l / 2
    noise = max(float(specular.std(axis=1).max()), 1e-5)
    fit = fit_region(specular.ravel(), alpha.ravel(), np.ones(alpha.size), noise, 3 * noise)
    rho = ((full - black) / np.cos(angles)[:, None, None]).mean(axis=1)          # (angles, 3)
    return {"material": material.name, "variant": variant, "sigma": fit.sigma, "k": fit.k,
            "sigma_linear": fit.sigma_linear, "k_linear": fit.k_linear, "matte": fit.matte,
            "sigma_design": material.sigma, "k_design": material.k,
            "albedo_set": [float(v) for v in albedo], "albedo_effective": [float(v) for v in rho.mean(axis=0)],
            "albedo_effective_spread": [float(v) for v in rho.max(axis=0) - rho.min(axis=0)],
            "angles_deg": list(GONIO_ANGLES_DEG),
            "specular": [float(v) for v in specular.mean(axis=1)],
            "check": [{"angle_deg": a, "rendered": float(v), "model": float(m), "ratio": float(v / m) if m > 0 else None}
                      for a, v, m in ((a, v, 0.0 if fit.matte else lobe(math.radians(a / 2), 1.0, fit.sigma, fit.k))
                                      for a, v in zip(GONIO_CHECK_DEG, check))]}


def matte_result(material, variant):
    """The :func:`gonio_result` entry of a matte material (k = 0): nothing to measure, σ = MATTE_SIGMA."""
    return {"material": material.name, "variant": variant, "sigma": MATTE_SIGMA, "k": 0.0,
            "sigma_linear": float("nan"), "k_linear": float("nan"), "matte": True,
            "sigma_design": material.sigma, "k_design": 0.0,
            "albedo_set": [1.0, 1.0, 1.0], "albedo_effective": [1.0, 1.0, 1.0]}


def true_maps(spec, table):
    """The true maps of ``spec``: σ, k of each material from ``table`` (its :func:`gonio_result`
    per material, in ``spec.materials`` order), the albedo scaled by each material's effective ÷ set
    albedo, the analytic normals and the height (mm). A :class:`~glossscan_core.synthetic.SheetMaps`."""
    sigma = np.array([g["sigma"] for g in table], np.float32)[spec.labels]
    kmap = np.array([g["k"] for g in table], np.float32)[spec.labels]
    gain = np.array([np.asarray(g["albedo_effective"]) / np.maximum(g["albedo_set"], 1e-6) for g in table],
                    np.float32)[spec.labels]
    return SheetMaps(np.clip(spec.albedo * gain, 0, None).astype(np.float32),
                     normals_from_height(spec.height, spec.dpi), spec.height, sigma, kmap, spec.dpi)


# --------------------------------------------------------------------------- the scanner's lamp and sensor
#: reflectance of the simulated white reference (linear lamp).
WHITE_REFLECTANCE = 0.9


def area_lamp_power(distance, length, width, irradiance=math.pi):
    """Watts of a Lambertian rectangular emitter (length × width, m) that give ``irradiance`` W/m²
    on its axis at ``distance`` (m); the default π is a sun of strength π.

    Radiance L = P/(π·A); a thin strip of half-length a seen face-on from its centre line gives
    E = L·w·∫ d²/(d² + x²)² dx = L·w·(a/(d² + a²) + atan(a/d)/d) (→ L·w·π/(2d) for a long lamp).
    """
    a = length / 2.0
    view = width * (a / (distance**2 + a**2) + math.atan(a / distance) / distance)
    return math.pi * (length * width) * irradiance / max(view, 1e-12)


def scanner_codes(values, bit_depth, exposure, read_noise, shot_noise, rng):
    """Scanner codes of rendered ``values``: round(clip(exposure·v + noise)·(2^bits − 1)).

    The noise model of ``synthetic.quantise`` (variance read_noise² + shot_noise·exposure·v), with
    the normal draws made in float64 and cast to float32 (which the Cycles suite's figures assume).
    """
    top = (1 << bit_depth) - 1
    v = exposure * np.maximum(values, 0.0)
    noisy = v + rng.standard_normal(v.shape).astype(np.float32) * np.sqrt(read_noise**2 + shot_noise * v)
    return np.round(np.clip(noisy, 0.0, 1.0) * top).astype(np.uint16 if bit_depth == 16 else np.uint8)
