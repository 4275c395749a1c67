"""Homogeneous regions (materials) of a sheet: colour clusters of the albedo, split by gloss.

The paper (§7) leaves sheets of non-uniform colour and material as future work: σ and k are
fitted per homogeneous area. Regions here are clusters of the albedo in CIE L*a*b*, so that one
distance means one perceived colour difference (ΔE*ab), split where the flat pixels of one colour
hold two glosses (:func:`split_by_gloss`).
"""
import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.stats import median_abs_deviation

from .errors import GlossScanError
from .parallel import map_chunks

#: most regions a label map can hold (labels are uint8).
MAX_REGIONS = 255
#: Largest mean ΔE*ab from a pixel to its cluster centre that still counts as one colour.
DEFAULT_TOLERANCE = 4.0


#: linear sRGB / Rec. 709 (D65) to CIE XYZ (IEC 61966-2-1) and the D65 white, as colour-science's
#: RGB_COLOURSPACES["sRGB"] has them. Written out because importing colour-science (which loads
#: matplotlib when installed) took 1.1 s of every reconstruct; tests/test_regions.py compares with it.
_RGB_TO_XYZ = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
_WHITE_XYZ = np.array([0.9504559270516716, 1.0, 1.0890577507598784])


def albedo_to_lab(albedo):
    """Linear Rec.709 (D65) albedo (..., 3) or grey (..., 1) to CIE L*a*b* (CIE 15:2004), float32."""
    albedo = np.clip(np.asarray(albedo, dtype=np.float64), 0.0, None)
    if albedo.shape[-1] == 1:
        albedo = np.repeat(albedo, 3, axis=-1)
    t = (albedo @ _RGB_TO_XYZ.T) / _WHITE_XYZ
    eps, kappa = 216 / 24389, 24389 / 27
    f = np.where(t > eps, np.cbrt(t), (kappa * t + 16) / 116)
    lab = np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)
    return lab.astype(np.float32)


def segment_albedo(albedo, mask=None, max_regions=6, tolerance=DEFAULT_TOLERANCE, min_fraction=0.002,
                   sample_size=20_000, seed=0):
    """Label map (H, W) uint8 of colour regions, and the region centres in L*a*b* (R, 3).

    k-means in L*a*b* on a deterministic sample of ``sample_size`` pixels, for K = 1, 2, …
    ``max_regions``; the smallest K whose mean ΔE*ab to the centres is ≤ ``tolerance`` wins.
    Clusters holding less than ``min_fraction`` of the sample are merged into the nearest
    other one. Pixels outside ``mask`` get the label of their nearest centre too. Only pixels
    with a finite albedo are sampled (non-finite ones get label 0); every centre returned labels
    at least one pixel. Raises GlossScanError when no pixel's albedo is finite.
    """
    if not 1 <= int(max_regions) <= MAX_REGIONS:
        raise GlossScanError(f"max_regions is {max_regions}; give a number of colour regions from 1 to {MAX_REGIONS}")
    h, w = albedo.shape[:2]
    flat = albedo.reshape(-1, albedo.shape[-1])
    mask = None if mask is None else np.asarray(mask, bool).ravel()
    if not (np.isfinite(flat.min()) and np.isfinite(flat.max())):   # two reductions; NaN fails both
        finite = np.isfinite(flat).all(axis=1)
        if not finite.any():
            raise GlossScanError("no pixel of the albedo is finite, so it has no colour regions; the passes "
                                 "hold no usable value (check the session's light intensities and files)")
        inside = finite if mask is None else finite & mask
        mask = inside if inside.any() else finite
    rng = np.random.default_rng(seed)
    pick = _sample_pixels(mask, h * w, sample_size, rng)
    sample = albedo_to_lab(flat[pick])
    centres = sample.mean(axis=0, keepdims=True)
    for k in range(1, max_regions + 1):
        if k > 1:
            centres, _ = kmeans2(sample.astype(np.float64), k, minit="++", seed=rng.integers(1 << 31))
        d = np.linalg.norm(sample[:, None, :] - centres[None, :, :], axis=2)
        if d.min(axis=1).mean() <= tolerance:
            break
    centres = _merge_small(sample, np.asarray(centres, np.float32), min_fraction)
    return compact_regions(label_pixels(albedo, centres), centres)


def compact_regions(labels, centres):
    """(labels, centres) without the centres that label no pixel, the others renumbered in order,
    so that every label 0 … R − 1 of the map has pixels and ``labels.max() + 1 == len(centres)``."""
    counts = np.bincount(labels.ravel(), minlength=len(centres))
    keep = counts[:len(centres)] > 0
    if keep.all():
        return labels, centres
    new = (np.cumsum(keep) - 1).astype(np.uint8)
    return new[labels], centres[keep]


def _sample_pixels(mask, size, count, rng):
    """Flat indices (sorted) of about ``count`` distinct pixels drawn from ``mask`` (None: all ``size``).

    Drawn with replacement and deduplicated, O(count) unlike a permutation of every pixel; from a
    mask that holds most pixels by rejection, without listing the masked pixels (35 M on an A4 page).
    """
    share = 1.0 if mask is None else float(np.count_nonzero(mask)) / size
    if share == 0.0:
        mask, share = None, 1.0
    if share >= 0.05:
        drawn = np.unique(rng.integers(0, size, int(min(count, share * size) / share)))
        return drawn if mask is None else drawn[mask[drawn]]
    inside = np.flatnonzero(mask)
    return inside[np.unique(rng.integers(0, inside.size, min(count, inside.size)))]


#: Levels per channel of the labelling table, spaced evenly in ρ^(1/3) over [0, LUT_MAX]
#: (like L*): one level is about 116·(2^(1/3))/96 ≈ 1.5 ΔE*ab, well inside the tolerance.
LUT_LEVELS = 96
LUT_MAX = 2.0
#: finer linear steps that map a channel value to its level.
_FINE_STEPS = 8192


def label_pixels(albedo, centres, band_pixels=1 << 18):
    """Label (H, W) uint8 of the nearest centre in L*a*b* for every pixel of ``albedo`` (H, W, C).

    Instead of converting every pixel to L*a*b*, the nearest centre is tabulated once on a
    grid of LUT_LEVELS per channel and each pixel looks its cell up (two table reads); a pixel
    beyond the table (a channel above LUT_MAX) is converted and labelled exactly, one with a
    non-finite channel gets label 0.
    """
    h, w, ch = albedo.shape
    grid = LUT_MAX * np.linspace(0.0, 1.0, LUT_LEVELS) ** 3  # the ρ of each level
    fine = np.cbrt((np.arange(_FINE_STEPS) + 0.5) / _FINE_STEPS)
    level = np.clip(np.rint(fine * (LUT_LEVELS - 1)), 0, LUT_LEVELS - 1).astype(np.int32)
    if ch == 1:
        table = _nearest(albedo_to_lab(grid[:, None]), centres).astype(np.uint8)
        strides = np.array([1])
    else:
        mesh = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), axis=-1).reshape(-1, 3)
        table = _nearest(albedo_to_lab(mesh), centres).astype(np.uint8)
        strides = np.array([LUT_LEVELS * LUT_LEVELS, LUT_LEVELS, 1])
    level_by_channel = [level * int(st) for st in strides]
    flat = albedo.reshape(-1, ch)
    labels = np.empty(h * w, np.uint8)   # len(centres) ≤ MAX_REGIONS
    scale = np.float32(_FINE_STEPS / LUT_MAX)

    def band(rows):
        values = flat[rows]
        # fmax/fmin take NaN to 0: a NaN cast to an index is undefined
        fine_idx = np.fmin(np.fmax(values * scale, 0), _FINE_STEPS - 1).astype(np.int32)
        index = level_by_channel[0][fine_idx[:, 0]]
        for c in range(1, ch):
            index += level_by_channel[c][fine_idx[:, c]]
        labels[rows] = table[index]
        if not values.max() <= LUT_MAX:   # beyond the table, or NaN
            beyond = np.flatnonzero(~(values <= LUT_MAX).all(axis=1))
            exact = values[beyond]
            ok = np.isfinite(exact).all(axis=1)
            labels[rows][beyond] = np.where(ok, _nearest(albedo_to_lab(np.where(ok[:, None], exact, 0)), centres), 0)

    map_chunks(band, h * w, band_pixels)
    return labels.reshape(h, w)


def _nearest(lab, centres):
    d = ((lab[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
    return d.argmin(axis=1).astype(np.int32)


def _merge_small(sample, centres, min_fraction):
    """Drop centres that win less than ``min_fraction`` of the sample (their pixels go to the nearest)."""
    while len(centres) > 1:
        share = np.bincount(_nearest(sample, centres), minlength=len(centres)) / len(sample)
        smallest = int(share.argmin())
        if share[smallest] >= min_fraction:
            break
        centres = np.delete(centres, smallest, axis=0)
    # order regions by size, largest first, so label 0 is the sheet's main material
    share = np.bincount(_nearest(sample, centres), minlength=len(centres))
    return centres[np.argsort(-share, kind="stable")]


#: a pixel is flat for :func:`split_by_gloss` when its normal is within this angle of +z (degrees):
#: there every lamp and the reflector see one half-angle, so the specular excess is the material's
FLAT_NORMAL_DEG = 3.0
#: a region is split by gloss where its flat pixels' specular excess falls into two groups whose
#: medians differ by at least this many pooled robust spreads (Otsu's halves of one unimodal group
#: lie 2.3 (Gaussian) to 2.7 (gamma, uniform) spreads apart)
GLOSS_SPLIT_SEPARATION = 8.0
#: … and by at least this much linear reflectance (the excess of one material over another's)
GLOSS_SPLIT_MIN_GAP = 0.02
#: … each group holding at least this share of the region's flat pixels, and MIN_GLOSS_GROUP of them
GLOSS_SPLIT_MIN_SHARE = 0.02
MIN_GLOSS_GROUP = 100


def otsu_threshold(values, bins=256, value_range=None):
    """Otsu's threshold of ``values`` (1-D) in a histogram of ``bins`` over ``value_range`` (default
    their range): the bin edge that maximises the between-class variance, the middle one of the
    edges that do where they span empty bins between the classes; None where no edge has a value
    on both sides."""
    counts, edges = np.histogram(values, bins=bins, range=value_range)
    mids = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(counts)[:-1].astype(np.float64)
    w1 = counts.sum() - w0
    m0 = np.cumsum(counts * mids)[:-1]
    ok = (w0 > 0) & (w1 > 0)
    if not ok.any():
        return None
    mean0 = np.where(ok, m0 / np.maximum(w0, 1), 0)
    mean1 = np.where(ok, ((counts * mids).sum() - m0) / np.maximum(w1, 1), 0)
    between = np.where(ok, w0 * w1 * (mean0 - mean1) ** 2, -1)
    best = np.flatnonzero(between >= between.max() * (1 - 1e-9))
    return float(edges[1:-1][best[len(best) // 2]])


def gloss_split(excess):
    """The threshold of specular excess that splits the flat pixels ``excess`` (1-D) of one region
    into two materials, or None where one gloss explains them (:data:`GLOSS_SPLIT_SEPARATION`,
    :data:`GLOSS_SPLIT_MIN_GAP`, :data:`GLOSS_SPLIT_MIN_SHARE`)."""
    excess = excess[np.isfinite(excess)]
    if excess.size < 2 * MIN_GLOSS_GROUP:
        return None
    lo, hi = np.percentile(excess, (0.5, 99.5))
    t = otsu_threshold(excess, value_range=(lo, hi)) if hi > lo else None
    if t is None:
        return None
    low, high = excess[excess <= t], excess[excess > t]
    least = max(MIN_GLOSS_GROUP, GLOSS_SPLIT_MIN_SHARE * excess.size)
    if low.size < least or high.size < least:
        return None
    gap = float(np.median(high) - np.median(low))
    spread = np.sqrt((low.size * median_abs_deviation(low, scale="normal") ** 2
                      + high.size * median_abs_deviation(high, scale="normal") ** 2) / excess.size)
    return t if gap >= max(GLOSS_SPLIT_SEPARATION * spread, GLOSS_SPLIT_MIN_GAP) else None


def split_by_gloss(labels, centres, albedo, excess, flat, usable, max_regions=6):
    """Regions split where their flat pixels hold two glosses: (labels, centres, number of splits).

    Colour cannot tell two materials of one colour apart (a dark, glossy paper and the dark, matte
    lid it lies on), nor a lamp's lobe that lifts a glossy paper's albedo to its ink's. On a flat
    pixel every lamp and the reflector see one half-angle, so the reflector pass's excess over the
    Lambert prediction of the photometric-stereo albedo, ``excess`` (H, W), is a constant of the
    material (its lobe at the reflector less the lamps' lobe the albedo took in), whatever its
    albedo. A region whose ``flat`` pixels' excess falls into two groups (:func:`gloss_split`) is
    split: its flat pixels by the threshold, each other pixel of it as its nearest flat pixel
    (materials are areas, not slopes; a slope's colour may be a highlight's). Splits are repeated
    on the parts until none is justified or ``max_regions`` are reached. ``flat`` and ``usable``
    (H, W) bool: the flat and the solved pixels; a new region's centre is the L*a*b* of its solved
    pixels' mean ``albedo``.
    """
    from scipy import ndimage
    labels, centres, splits = labels.copy(), list(np.asarray(centres, np.float32)), 0
    queue = list(range(len(centres)))
    while queue and len(centres) < max_regions:
        r = queue.pop(0)
        mine = labels == r
        on = mine & flat & usable
        t = gloss_split(excess[on])
        if t is None:
            continue
        glossier = on & (excess > t)
        nearest = ndimage.distance_transform_edt(~on, return_distances=False, return_indices=True)
        moved = mine & glossier[nearest[0], nearest[1]]
        del nearest
        new = len(centres)
        labels[moved] = new
        centres[r] = albedo_to_lab(albedo[mine & ~moved & usable].mean(axis=0))
        centres.append(albedo_to_lab(albedo[moved & usable].mean(axis=0)))
        splits += 1
        queue += [r, new]
    return labels, np.asarray(centres, np.float32), splits


def upsample_labels(coarse, stride, rows, width, albedo, centres):
    """Labels (len(rows), width) uint8 of full-resolution ``rows`` from the sheet stage's label map
    ``coarse``, made on every ``stride``-th row and column: each pixel takes its nearest sample's
    label where the 2 × 2 samples around it agree, and of their labels the one whose centre is
    nearest its ``albedo``'s colour (L*a*b*) where they do not."""
    ys = np.arange(rows.start, rows.stop) / stride
    xs = np.arange(width) / stride
    y0 = np.minimum(np.floor(ys).astype(int), coarse.shape[0] - 1)
    x0 = np.minimum(np.floor(xs).astype(int), coarse.shape[1] - 1)
    y1, x1 = np.minimum(y0 + 1, coarse.shape[0] - 1), np.minimum(x0 + 1, coarse.shape[1] - 1)
    cand = np.stack([coarse[np.ix_(y, x)] for y in (y0, y1) for x in (x0, x1)])      # (4, rows, width)
    near = coarse[np.ix_(np.where(ys - y0 > 0.5, y1, y0), np.where(xs - x0 > 0.5, x1, x0))]
    out = near.astype(np.uint8)
    mixed = (cand != cand[:1]).any(axis=0)
    if mixed.any():
        lab = albedo_to_lab(albedo[mixed])
        options = cand[:, mixed]                                                      # (4, M)
        d = ((lab[None] - np.asarray(centres, np.float32)[options]) ** 2).sum(axis=-1)
        out[mixed] = options[d.argmin(axis=0), np.arange(options.shape[1])]
    return out
