"""The procedural validation corpus: seeded Cycles sheets drawn from families of relief, colour and gloss.

The fixed suite (``scanner.VALIDATION_SHEETS``) is a handful of hand-made sheets; constants chosen
on it can overfit it. The corpus draws each sheet from its seed alone:

* relief (:data:`RELIEF_FAMILIES`): sparse or dense Gaussian bumps, ridges (parallel or rings),
  embossing (raised blocks and rings), crumple, fibres, flat; every non-flat relief is scaled
  so that its steepest slope is a drawn angle (up to :data:`MAX_SLOPE_DEG`);
* colour (:data:`COLOUR_FAMILIES`): uniform, stripes (two tones), patches (three or four
  colours), print (ink blocks on paper, a second material), mottle (one colour, ±4 % noise);
* gloss: σ log-uniform in :data:`SIGMA_RANGE` (rad), k log-uniform in :data:`K_RANGE` and
  below what a Glossy BSDF can reflect (c = 8σ²k ≤ 0.9: ``microfacet.glossy_from_torrance_sparrow``);
  one sheet in :data:`GOLD_EVERY` is a white lobe over a dark saturated body, like the paper's
  gold sticker (Table 2: σ ≈ 0.11, k ≈ 0.95).

The relief and colour families go round-robin over the seeds, so that both halves of the
:func:`split` hold every family. Lengths are mm, the albedo linear Rec.709.
"""
import hashlib
import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from .cycles_sheets import GlossMaterial, SheetSpec
from .errors import SimulatorError
from .synthetic import gaussian_bumps, normals_from_height

RELIEF_FAMILIES = ("sparse-bumps", "dense-bumps", "ridges", "emboss", "crumple", "fibres", "flat")
COLOUR_FAMILIES = ("uniform", "stripes", "patches", "print", "mottle")
#: the colour families whose sheet is one material of one colour (so one region)
UNIFORM_COLOUR = ("uniform",)
MAX_SLOPE_DEG = 40.0
SIGMA_RANGE = (0.05, 0.5)
K_RANGE = (0.02, 1.5)
#: most a Cycles Glossy BSDF colour may be (c = 8σ²k); above it the lobe would not conserve energy
MAX_GLOSSY_COLOUR = 0.9
#: every GOLD_EVERY-th seed (from GOLD_EVERY − 1) is a gold-sticker-like sheet (odd: in both halves)
GOLD_EVERY = 5
#: the corpus's size by default (seeds 0 … 47), half for tuning, half for checking
DEFAULT_SHEETS = 48
SPLITS = ("tune", "check")


@dataclass(frozen=True)
class CorpusEntry:
    """What seed ``seed`` draws: its families, its half of the split, its name."""

    seed: int
    relief: str
    colour: str
    gold: bool

    @property
    def split(self):
        return split(self.seed)

    @property
    def name(self):
        return f"s{self.seed:03d}-{self.relief}-{'gold' if self.gold else self.colour}"

    @property
    def uniform(self):
        """One material of one colour: a sheet that must come out as one region."""
        return self.gold or self.colour in UNIFORM_COLOUR


def split(seed):
    """'tune' (even seeds) or 'check' (odd): fixed once by the seed. The relief families cycle with an odd
    period (7) and gold with another (5), so both halves hold every family."""
    return SPLITS[int(seed) & 1]


def entry(seed):
    """The :class:`CorpusEntry` of ``seed``."""
    seed = int(seed)
    if seed < 0:
        raise SimulatorError(f"corpus seeds are ≥ 0, not {seed}")
    gold = seed % GOLD_EVERY == GOLD_EVERY - 1
    return CorpusEntry(seed, RELIEF_FAMILIES[seed % len(RELIEF_FAMILIES)],
                       "uniform" if gold else COLOUR_FAMILIES[(seed // len(RELIEF_FAMILIES)) % len(COLOUR_FAMILIES)],
                       gold)


def entries(count=DEFAULT_SHEETS, halves=SPLITS, families=None):
    """The corpus's entries among seeds 0 … count−1 in ``halves``, whose relief or colour family
    (or 'gold') is in ``families`` (None: every family)."""
    out = [entry(s) for s in range(int(count))]
    wanted = None if families is None else set(families)
    unknown = (wanted or set()) - set(RELIEF_FAMILIES) - set(COLOUR_FAMILIES) - {"gold"}
    if unknown:
        raise SimulatorError(f"unknown corpus famil{'ies' if len(unknown) > 1 else 'y'} {', '.join(sorted(unknown))}; "
                             f"choose from {', '.join(RELIEF_FAMILIES + COLOUR_FAMILIES)}, gold")
    return [e for e in out if e.split in halves
            and (wanted is None or {e.relief, e.colour, "gold" if e.gold else ""} & wanted)]


# --------------------------------------------------------------------------- relief
def _scale_to_slope(height, pitch, slope_deg):
    """``height`` scaled so that its steepest slope is ``slope_deg``."""
    gy, gx = np.gradient(height, pitch)
    steepest = float(np.sqrt(gx * gx + gy * gy).max())
    return height * (math.tan(math.radians(slope_deg)) / steepest) if steepest > 0 else height


def _random_blocks(rng, shape, count, largest):
    """(H, W) bool union of ``count`` = (low, high) random rectangles, each side H/12 … H/``largest``."""
    h, w = shape
    mask = np.zeros(shape, bool)
    for _ in range(int(rng.integers(*count))):
        bh, bw = rng.integers(h // 12, h // largest, 2)
        y0, x0 = rng.integers(0, h - bh), rng.integers(0, w - bw)
        mask[y0:y0 + bh, x0:x0 + bw] = True
    return mask


def _relief(family, rng, shape, dpi):
    h, w = shape
    pitch = 25.4 / dpi
    extent = w * pitch
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    if family == "flat":
        return np.zeros(shape)
    if family in ("sparse-bumps", "dense-bumps"):
        n, width = (int(rng.integers(4, 10)), (0.05, 0.12)) if family == "sparse-bumps" else \
            (int(rng.integers(30, 60)), (0.02, 0.05))
        widths = rng.uniform(*width, n) * extent
        height = gaussian_bumps(shape, dpi, rng.uniform(0.05, 0.95, (n, 2)), widths, widths * rng.choice([-1, 1], n))
    elif family == "ridges":
        period = rng.uniform(12.0, 40.0)                     # px
        if rng.random() < 0.5:                               # parallel ridges of random direction
            a = rng.uniform(0, np.pi)
            d = xx * np.cos(a) + yy * np.sin(a)
        else:                                                # rings about a random centre
            d = np.hypot(xx - rng.uniform(0, w), yy - rng.uniform(0, h))
        height = np.sin(2 * np.pi * d / period) ** 2
    elif family == "emboss":
        mask = _random_blocks(rng, shape, (5, 12), 4)
        r = np.hypot(xx - rng.uniform(0.3, 0.7) * w, yy - rng.uniform(0.3, 0.7) * h)
        mask ^= np.abs(r - rng.uniform(0.2, 0.35) * w) < rng.uniform(2.0, 5.0)   # one embossed ring
        height = gaussian_filter(mask.astype(np.float64), rng.uniform(1.5, 3.0))
    elif family == "crumple":
        height = np.zeros(shape)
        for _ in range(int(rng.integers(6, 14))):
            a = rng.uniform(0, np.pi)
            d = (xx - rng.uniform(0, w)) * np.cos(a) + (yy - rng.uniform(0, h)) * np.sin(a)
            height += rng.choice([-1, 1]) * rng.uniform(0.5, 1.0) * np.sqrt(d * d + 4.0)
        height = gaussian_filter(height, 1.0)
        height -= np.polyval(np.polyfit(xx.ravel(), height.ravel(), 1), xx)
        height -= np.polyval(np.polyfit(yy.ravel(), height.ravel(), 1), yy)    # no overall tilt
    elif family == "fibres":
        acc = np.zeros(shape)
        n = int(rng.integers(150, 300))
        t = np.linspace(0.0, 1.0, 4 * h)
        c = rng.uniform(0, 1, (n, 2)) * (h, w)
        a = rng.uniform(0, np.pi, n)
        length = rng.uniform(h / 8, h / 3, n)
        ys = c[:, :1] + (t - 0.5) * (length * np.sin(a))[:, None]
        xs = c[:, 1:] + (t - 0.5) * (length * np.cos(a))[:, None]
        ok = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
        np.add.at(acc, (ys[ok].astype(int), xs[ok].astype(int)), 1.0)
        height = gaussian_filter(np.minimum(acc, 4.0), 1.2)
    else:
        raise SimulatorError(f"unknown relief family {family!r}; choose one of {', '.join(RELIEF_FAMILIES)}")
    return _scale_to_slope(height, pitch, rng.uniform(10.0, MAX_SLOPE_DEG) if family != "fibres"
                           else rng.uniform(5.0, 20.0))


# --------------------------------------------------------------------------- colour and gloss
def _colour(rng):
    """A linear albedo (3,) of some hue and lightness."""
    lightness = rng.uniform(0.08, 0.85)
    tint = rng.dirichlet((2.0, 2.0, 2.0)) * 3.0
    return np.clip(lightness * (0.5 + 0.5 * tint * rng.uniform(0.0, 1.0)), 0.02, 0.95)


def _gloss(rng, name):
    sigma = math.exp(rng.uniform(*np.log(SIGMA_RANGE)))
    k = min(math.exp(rng.uniform(*np.log(K_RANGE))), MAX_GLOSSY_COLOUR / (8.0 * sigma * sigma))
    return GlossMaterial(name, round(sigma, 4), round(k, 4))


def _pattern(family, rng, shape):
    """Labels (H, W) int32 into the colours of ``family``, and the number of colours."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    if family in ("uniform", "mottle"):
        return np.zeros(shape, np.int32), 1
    if family == "stripes":
        a = rng.uniform(0, np.pi)
        d = xx * np.cos(a) + yy * np.sin(a)
        return ((d // rng.uniform(16.0, 48.0)) % 2).astype(np.int32), 2
    if family == "patches":
        n = int(rng.integers(3, 5))
        seeds = rng.uniform(0, 1, (n, 2)) * (h, w)           # Voronoi cells
        d = (yy[..., None] - seeds[:, 0]) ** 2 + (xx[..., None] - seeds[:, 1]) ** 2
        labels = d.argmin(axis=-1).astype(np.int32)
        return np.searchsorted(np.unique(labels), labels).astype(np.int32), len(np.unique(labels))
    if family == "print":
        return _random_blocks(rng, shape, (6, 12), 3).astype(np.int32), 2
    raise SimulatorError(f"unknown colour family {family!r}; choose one of {', '.join(COLOUR_FAMILIES)}")


def corpus_sheet(seed, size=256, dpi=300.0):
    """The corpus sheet of ``seed``: a :class:`~glossscan_core.cycles_sheets.SheetSpec`, ``size`` px square.

    Its ``kind`` is the entry's name. Colours that differ get their own material only on a
    print (ink over paper) and on patches (every colour its own gloss); stripes and mottle are
    one material of two tones or of noisy colour.
    """
    e = entry(seed)
    rng = np.random.default_rng([20261217, e.seed])
    shape = (int(size), int(size))
    height = _relief(e.relief, rng, shape, dpi)
    labels, n_colours = _pattern(e.colour, rng, shape)
    if e.gold:
        colours = [np.array([0.30, 0.20, 0.05]) * rng.uniform(0.7, 1.2)]
        materials = [GlossMaterial("gold foil", round(rng.uniform(0.09, 0.14), 4), round(rng.uniform(0.7, 1.2), 4))]
    else:
        colours = [_colour(rng) for _ in range(n_colours)]
        if e.colour == "patches":
            materials = [_gloss(rng, f"patch {i}") for i in range(n_colours)]
        elif e.colour == "print":
            materials = [_gloss(rng, "paper"), _gloss(rng, "ink")]
        else:
            materials = [_gloss(rng, "sheet")]
    albedo = np.asarray(colours, np.float32)[labels]
    if e.colour == "mottle":
        noise = gaussian_filter(rng.standard_normal(shape), 3.0)
        albedo = albedo * (1.0 + 0.04 * noise / max(noise.std(), 1e-12))[..., None]
    material_of = labels if len(materials) == n_colours else np.zeros_like(labels)   # stripes: one material
    # materials are named per sheet, so that their goniometric truth is measured for this sheet
    materials = [GlossMaterial(f"{e.name} {m.name}", m.sigma, m.k) for m in materials]
    return SheetSpec(e.name, height.astype(np.float32), np.clip(albedo, 0.0, 1.0).astype(np.float32),
                     material_of.astype(np.int32), materials, float(dpi))


def max_slope_deg(spec):
    """Steepest slope of a sheet's true normals, degrees."""
    n = normals_from_height(spec.height, spec.dpi)
    return float(np.degrees(np.arccos(np.clip(n[..., 2], -1, 1))).max())


def spec_digest(spec, *extra):
    """SHA-256 (hex) of everything a render depends on: the sheet's arrays and materials and ``extra``."""
    d = hashlib.sha256()
    for a in (spec.height, spec.albedo, spec.labels):
        d.update(np.ascontiguousarray(a).tobytes())
        d.update(str(a.shape).encode())
    d.update(repr([(m.name, m.sigma, m.k) for m in spec.materials]).encode())
    d.update(repr((spec.dpi, *extra)).encode())
    return d.hexdigest()
