"""ColorChecker charts: layout, location in a scan, and patch measurement.

A scan of a 24-patch ColorChecker is located from the centres of its four corner patches, or
automatically from the chart card's outline; each patch's centre is measured by a robust mean.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull

with warnings.catch_warnings():   # colour-science warns that matplotlib (plotting only) is absent
    warnings.simplefilter("ignore")
    import colour
from ..errors import ChartError, ColourCorrectionError
from .spectra import FINE_SHAPE, quiet, reflectance_set, reflectance_to_xyz, white_xy

__all__ = ['ChartLayout', 'COLORCHECKER_CLASSIC', 'patch_centres', 'card_patch_corners', 'locate_chart', 'measure_patches', 'reference_xyz']


# --------------------------------------------------------------------------- chart geometry
@dataclass(frozen=True)
class ChartLayout:
    """Geometry of a patch chart, millimetres: ``rows × cols`` square patches of side ``patch_mm``
    at centre spacing ``pitch_mm``, the grid centred on a card of ``card_mm`` (width, height).
    Patches are numbered row by row from the top left in the chart's reading orientation."""

    rows: int = 4
    cols: int = 6
    pitch_mm: float = 44.5
    patch_mm: float = 40.0
    card_mm: tuple[float, float] = (279.4, 215.9)

    @property
    def patches(self) -> int:
        return self.rows * self.cols

    def centres_mm(self) -> np.ndarray:
        """(patches, 2) patch centres (x right, y down) on the card, mm."""
        r, c = np.divmod(np.arange(self.patches), self.cols)
        x = self.card_mm[0] / 2 + (c - (self.cols - 1) / 2) * self.pitch_mm
        y = self.card_mm[1] / 2 + (r - (self.rows - 1) / 2) * self.pitch_mm
        return np.stack([x, y], axis=1)


#: The simulated ColorChecker Classic (X-Rite's 279 × 216 mm card, 4 × 6 patches). Automatic
#: location relies on these proportions; for a real chart of other proportions give the corners.
COLORCHECKER_CLASSIC = ChartLayout()


def _homography(src, dst) -> np.ndarray:
    """3×3 projective map taking the 4 points ``src`` (4, 2) to ``dst`` (4, 2) (DLT, exact)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    A = np.zeros((8, 8))
    b = dst.reshape(-1)
    for i, ((x, y), (u, v)) in enumerate(zip(src, dst)):
        A[2 * i] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        A[2 * i + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
    try:
        h = np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        raise ChartError(f"the four corners {dst.tolist()} are degenerate (three on a line or two equal); "
                         "give the centres of the four corner patches") from None
    return np.append(h, 1.0).reshape(3, 3)


def _apply_h(H, pts) -> np.ndarray:
    p = np.c_[np.asarray(pts, float), np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def corner_ids(layout):
    return [0, layout.cols - 1, layout.patches - 1, layout.patches - layout.cols]


def patch_centres(corners, layout=COLORCHECKER_CLASSIC) -> np.ndarray:
    """(patches, 2) patch centres (x = column, y = row, pixels) from the centres of the four corner
    patches ``corners`` (4, 2) as (x, y) pixels, in the order first patch (top left: "dark skin"),
    top right ("bluish green"), bottom right ("black"), bottom left ("white"). A projective map,
    so a chart scanned at any angle (or photographed in perspective) is handled."""
    corners = np.asarray(corners, dtype=float)
    if corners.shape != (4, 2) or not np.isfinite(corners).all():
        raise ChartError(f"corners must be 4 (x, y) pixel positions, got {np.asarray(corners).tolist()}")
    edges = np.roll(corners, -1, axis=0) - corners
    turns = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    if np.abs(turns).min() < 1.0 or not (np.all(turns > 0) or np.all(turns < 0)):
        raise ChartError(f"the four corners {corners.tolist()} are degenerate or out of order (they must "
                         "go round the chart: top left, top right, bottom right, bottom left patch centres)")
    grid = layout.centres_mm()
    H = _homography(grid[corner_ids(layout)], corners)
    return _apply_h(H, grid)


def card_patch_corners(card_corners, layout=COLORCHECKER_CLASSIC) -> np.ndarray:
    """Corner-patch centres (4, 2) from the card's corners (4, 2) (x, y) px, ordered top left, top
    right, bottom right, bottom left of the card in reading orientation."""
    w, h = layout.card_mm
    H = _homography([[0, 0], [w, 0], [w, h], [0, h]], card_corners)
    return _apply_h(H, layout.centres_mm()[corner_ids(layout)])


def _min_area_rectangle(points) -> np.ndarray:
    """Corners (4, 2) of the smallest-area rectangle around ``points`` (rotating calipers over the
    convex hull's edges), in order around the rectangle."""
    hull = points[ConvexHull(points).vertices]
    edges = np.diff(np.vstack([hull, hull[:1]]), axis=0)
    angles = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2))
    c, s = np.cos(angles), np.sin(angles)
    rot = np.stack([np.stack([c, s], 1), np.stack([-s, c], 1)], 1)      # (A, 2, 2)
    proj = np.einsum("aij,nj->ani", rot, hull)                            # (A, N, 2)
    lo, hi = proj.min(axis=1), proj.max(axis=1)
    k = int(np.argmin(np.prod(hi - lo, axis=1)))
    (x0, y0), (x1, y1) = lo[k], hi[k]
    box = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    return box @ rot[k]                                                   # back to image axes


def locate_chart(image, layout=COLORCHECKER_CLASSIC, valid=None) -> list[np.ndarray]:
    """Candidate corner-patch centres of a chart in a scan, automatically: four (4, 2) arrays, one
    per reading of the card's outline (two rotations by 180°, two mirror images), for
    :func:`characterise` to choose from by fit residual.

    The card is the largest connected region that differs from the background (the median colour
    of the image's border, i.e. the scanner lid) by more than 6 robust standard deviations and at
    least 0.08, re-thresholded at half its contrast; the smallest rectangle enclosing its outline,
    widened by a quarter pixel on each side, is the card.
    Needs the chart surrounded by lid on every side, and the layout's card proportions.
    """
    img = np.asarray(image, dtype=np.float32)
    h, w = img.shape[:2]
    b = max(2, min(h, w) // 50)
    border = np.concatenate([img[:b].reshape(-1, img.shape[2]), img[-b:].reshape(-1, img.shape[2]),
                             img[:, :b].reshape(-1, img.shape[2]), img[:, -b:].reshape(-1, img.shape[2])])
    bg = np.median(border, axis=0)
    spread = 1.4826 * np.median(np.abs(border - bg), axis=0).max()
    fg = np.abs(img - bg).max(axis=2) > max(0.08, 6 * spread)
    if valid is not None:
        fg &= valid
    fg = ndimage.binary_fill_holes(ndimage.binary_opening(fg, iterations=2))
    labels, n = ndimage.label(fg)
    if n == 0:
        raise ChartError("no chart found: nothing in the scan differs from the background; check the "
                         "chart is on the platen, or give the corner patch centres (--corners)")
    sizes = ndimage.sum_labels(fg, labels, index=np.arange(1, n + 1))
    big = int(np.argmax(sizes)) + 1
    card = labels == big
    # Edge at half the card's contrast to the lid (a low threshold would take in blurred edge pixels).
    diff = np.abs(img - bg).max(axis=2)
    level = 0.5 * np.percentile(diff[card], 95)
    near = ndimage.binary_dilation(card, iterations=3)
    card = ndimage.binary_fill_holes(ndimage.binary_opening(near & (diff > level), iterations=1))
    labels, n = ndimage.label(card)
    card = labels == (int(np.argmax(ndimage.sum_labels(card, labels, np.arange(1, n + 1)))) + 1)
    if sizes[big - 1] < 0.05 * h * w:
        raise ChartError(f"no chart found: the largest object covers {sizes[big - 1] / (h * w):.1%} of "
                         "the scan; scan the chart larger or give the corner patch centres (--corners)")
    rows_, cols_ = np.nonzero(card ^ ndimage.binary_erosion(card))
    if rows_.min() == 0 or cols_.min() == 0 or rows_.max() == h - 1 or cols_.max() == w - 1:
        raise ChartError("the chart touches the edge of the scan, so its outline is unknown; leave a "
                         "margin of lid around it or give the corner patch centres (--corners)")
    box = _min_area_rectangle(np.c_[cols_, rows_].astype(float))
    centre = box.mean(axis=0)
    # hull pixel centres lie 0–1 px inside the edge (0 on slanted edges): move each side out by 0.25 px
    box = centre + (box - centre) * (1 + 0.25 * np.sqrt(2) / np.linalg.norm(box - centre, axis=1, keepdims=True))
    side = np.linalg.norm(np.roll(box, -1, axis=0) - box, axis=1)
    aspect = max(side[0], side[1]) / min(side[0], side[1])
    want = max(layout.card_mm) / min(layout.card_mm)
    if abs(aspect / want - 1) > 0.08:
        raise ChartError(f"the object found has aspect ratio {aspect:.3f}, the chart card {want:.3f}; "
                         "it is not the chart (or it is partly covered): give the corner patch centres (--corners)")
    if side[0] < side[1]:            # start at a corner whose next edge is the long one
        box = np.roll(box, -1, axis=0)
    out = []
    for start in (0, 2):
        ring = np.roll(box, -start, axis=0)
        out.append(card_patch_corners(ring, layout))                      # as found
        out.append(card_patch_corners(ring[[1, 0, 3, 2]], layout))        # mirror image
    return out


def measure_patches(image, centres, half_px, valid=None, min_fraction=0.5):
    """Robust mean colour of the centre of each patch.

    Samples the (2·half_px + 1)² pixels around each centre (x, y); per channel, the mean of the
    samples within 3 robust standard deviations (1.4826·MAD) of the median. Clipped pixels
    (``valid`` False) are left out; a patch with fewer than ``min_fraction`` usable samples, or
    a window leaving the image, raises :class:`ChartError`.

    Returns (means (P, C), robust standard deviations (P, C)), float64.
    """
    img = np.asarray(image)
    h, w = img.shape[:2]
    half = int(half_px)
    if half < 1:
        raise ChartError(f"patches are too small in this scan ({2 * half_px + 1:.1f} px sample window); "
                         "scan the chart at a higher resolution")
    centres = np.asarray(centres, dtype=float)
    cx, cy = np.rint(centres[:, 0]).astype(int), np.rint(centres[:, 1]).astype(int)
    if (cx - half < 0).any() or (cy - half < 0).any() or (cx + half >= w).any() or (cy + half >= h).any():
        raise ChartError("a patch lies (partly) outside the scan; check the corners (x = column, y = row "
                         "in pixels) or the chart's placement")
    d = np.arange(-half, half + 1)
    rr = (cy[:, None, None] + d[None, :, None]).repeat(len(d), 2).reshape(len(cy), -1)
    cc = (cx[:, None, None] + d[None, None, :]).repeat(len(d), 1).reshape(len(cx), -1)
    samples = img[rr, cc].astype(np.float64)                               # (P, K, C)
    ok = np.ones(rr.shape, bool) if valid is None else np.asarray(valid)[rr, cc]
    frac = ok.mean(axis=1)
    if (frac < min_fraction).any():
        bad = int(np.argmin(frac))
        raise ChartError(f"patch {bad + 1} has only {frac[bad]:.0%} unclipped pixels; rescan with a lower "
                         "exposure (the chart must not clip)")
    samples = np.where(ok[..., None], samples, np.nan)
    med = np.nanmedian(samples, axis=1, keepdims=True)
    sigma = 1.4826 * np.nanmedian(np.abs(samples - med), axis=1, keepdims=True)
    keep = np.abs(samples - med) <= 3 * sigma + 1e-12
    mean = np.nanmean(np.where(keep, samples, np.nan), axis=1)
    return mean, sigma[:, 0, :]


# --------------------------------------------------------------------------- reference, fit
def reference_xyz(reference="BabelColor Average") -> tuple[tuple[str, ...], np.ndarray]:
    """(patch names, XYZ (24, 3)) of a chart's patches under D65, perfect white Y = 1.

    Spectral sets of colour-science's ``SDS_COLOURCHECKERS`` are integrated with the CIE 1931 2°
    observer on 5 nm; the colorimetric ones of ``CCS_COLOURCHECKERS`` (xyY under their own
    illuminant, e.g. "ColorChecker24 - After November 2014" under D50) are adapted to D65 (CAT02)."""
    if reference in colour.SDS_COLOURCHECKERS:
        names, R = reflectance_set(reference, FINE_SHAPE)
        return names, reflectance_to_xyz(R, "D65", FINE_SHAPE)
    if reference in colour.CCS_COLOURCHECKERS:
        cc = colour.CCS_COLOURCHECKERS[reference]
        with quiet():
            xyz = colour.xyY_to_XYZ(np.array(list(cc.data.values())))
            w = colour.xy_to_XYZ(cc.illuminant)
            xyz = colour.adaptation.chromatic_adaptation_VonKries(
                xyz, w, colour.xy_to_XYZ(white_xy("D65")), transform="CAT02")
        return tuple(cc.data), xyz
    raise ColourCorrectionError(f"unknown chart reference {reference!r}; choose one of "
                                f"{', '.join(list(colour.SDS_COLOURCHECKERS) + list(colour.CCS_COLOURCHECKERS))}")
