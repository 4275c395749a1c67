"""Scanner colour characterisation with a ColorChecker: scanner RGB → CIE XYZ → working space.

A scan of a 24-patch ColorChecker is located (from the centres of its four corner patches, or
automatically from the chart card's outline), each patch's centre is measured by a robust mean,
and a correction from the scanner's white-calibrated RGB albedo to CIE XYZ (D65, CIE 1931 2°,
perfect white Y = 1) is fitted with colour-science: a 3×3 matrix (Cheung 2004, 3 terms) or a
root-polynomial (Finlayson 2015, degree 2 by default; exposure invariant, so it applies to
shaded pixels too). XYZ then goes to Blender's scene-linear working space, Rec.709 primaries
with the D65 white ("rec709"), or ACEScg (CAT02 to the ACES white). ΔE2000 per patch, mean
and max, before (scanner RGB taken as Rec.709) and after, and leave-one-out cross-validated,
are reported; the correction is stored as JSON with the session (``colour_correction.json``).
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull

with warnings.catch_warnings():   # colour-science warns that matplotlib (plotting only) is absent
    warnings.simplefilter("ignore")
    import colour
    from colour.characterisation import apply_matrix_colour_correction, matrix_colour_correction

from .errors import ChartError, ColourCorrectionError
from .imageio import atomic_write_text
from .spectral import FINE_SHAPE, _quiet, reflectance_set, reflectance_to_xyz, white_xy

__all__ = [
    "WORKING_SPACES", "xyz_to_working", "working_to_xyz", "ChartLayout", "COLORCHECKER_CLASSIC",
    "patch_centres", "card_patch_corners", "locate_chart", "measure_patches", "reference_xyz",
    "ColourCorrection", "fit_correction", "delta_e_2000", "Characterisation", "characterise",
    "write_correction", "load_correction", "session_correction", "correction_for_maps",
    "CORRECTION_FILE", "CORRECTION_FORMAT", "METHODS",
]

#: Working spaces: key → colour-science RGB colourspace. Blender's default scene-linear space is
#: linear Rec.709 (sRGB primaries, D65); ACEScg (AP1 primaries, ACES white) is the option.
WORKING_SPACES = {"rec709": "ITU-R BT.709", "acescg": "ACEScg"}
CORRECTION_FILE = "colour_correction.json"
CORRECTION_FORMAT = "glossscan-colour-correction"
#: Fitting methods: name → (colour-science method, polynomial degree).
METHODS = {"matrix": ("Cheung 2004", 1), "root-polynomial": ("Finlayson 2015", 2),
           "root-polynomial-3": ("Finlayson 2015", 3)}
_TERMS = {1: 3, 2: 6, 3: 13}   # root-polynomial terms per degree (Finlayson 2015)


# --------------------------------------------------------------------------- working space
def _space(space: str):
    if space not in WORKING_SPACES:
        raise ColourCorrectionError(f"unknown working space {space!r}; choose one of {', '.join(WORKING_SPACES)}")
    return colour.RGB_COLOURSPACES[WORKING_SPACES[space]]


def xyz_to_working(xyz, space="rec709") -> np.ndarray:
    """Scene-linear working-space RGB (..., 3) of D65-relative XYZ (perfect white Y = 1).

    The source white is the perfect diffuser under D65 integrated on :data:`SHAPE`, so that it
    maps to (1, 1, 1) in Rec.709; ACEScg adapts it to the ACES white with CAT02."""
    with _quiet():
        return colour.XYZ_to_RGB(np.asarray(xyz, dtype=np.float64), _space(space), illuminant=white_xy("D65"),
                                 chromatic_adaptation_transform="CAT02", apply_cctf_encoding=False)


def working_to_xyz(rgb, space="rec709") -> np.ndarray:
    """Inverse of :func:`xyz_to_working`: D65-relative XYZ (..., 3) of working-space RGB."""
    with _quiet():
        return colour.RGB_to_XYZ(np.asarray(rgb, dtype=np.float64), _space(space), illuminant=white_xy("D65"),
                                 chromatic_adaptation_transform="CAT02", apply_cctf_decoding=False)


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


def _corner_ids(layout):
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
    H = _homography(grid[_corner_ids(layout)], corners)
    return _apply_h(H, grid)


def card_patch_corners(card_corners, layout=COLORCHECKER_CLASSIC) -> np.ndarray:
    """Corner-patch centres (4, 2) from the card's corners (4, 2) (x, y) px, ordered top left, top
    right, bottom right, bottom left of the card in reading orientation."""
    w, h = layout.card_mm
    H = _homography([[0, 0], [w, 0], [w, h], [0, h]], card_corners)
    return _apply_h(H, layout.centres_mm()[_corner_ids(layout)])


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
        with _quiet():
            xyz = colour.xyY_to_XYZ(np.array(list(cc.data.values())))
            w = colour.xy_to_XYZ(cc.illuminant)
            xyz = colour.adaptation.chromatic_adaptation_VonKries(
                xyz, w, colour.xy_to_XYZ(white_xy("D65")), transform="CAT02")
        return tuple(cc.data), xyz
    raise ColourCorrectionError(f"unknown chart reference {reference!r}; choose one of "
                                f"{', '.join(list(colour.SDS_COLOURCHECKERS) + list(colour.CCS_COLOURCHECKERS))}")


def delta_e_2000(xyz_a, xyz_b) -> np.ndarray:
    """CIE ΔE2000 between D65-relative XYZ arrays (..., 3) (L*a*b* relative to the D65 white)."""
    white = white_xy("D65")
    with _quiet():
        return colour.delta_E(colour.XYZ_to_Lab(xyz_a, white), colour.XYZ_to_Lab(xyz_b, white), method="CIE 2000")


@dataclass(frozen=True)
class ColourCorrection:
    """Scanner RGB albedo → D65-relative CIE XYZ. ``matrix``: (3, terms) of colour-science's
    ``matrix_colour_correction`` for ``method`` (:data:`METHODS`)."""

    method: str
    matrix: np.ndarray
    info: dict = field(default_factory=dict, compare=False)

    def to_xyz(self, rgb) -> np.ndarray:
        """D65-relative XYZ (..., 3) of scanner RGB albedo (..., 3)."""
        cs_method, degree = METHODS[self.method]
        kwargs = {"degree": degree} if cs_method == "Finlayson 2015" else {"terms": 3}
        with _quiet():
            return apply_matrix_colour_correction(np.asarray(rgb, dtype=np.float64), self.matrix,
                                                  method=cs_method, **kwargs)

    def apply(self, rgb, space="rec709") -> np.ndarray:
        """Working-space albedo (..., 3) float32 of scanner RGB albedo (..., 3)."""
        rgb = np.asarray(rgb, dtype=np.float32)
        out = np.empty(rgb.shape, np.float32)
        flat_in, flat_out = rgb.reshape(-1, 3), out.reshape(-1, 3)
        step = 1 << 20
        for a in range(0, len(flat_in), step):      # bounded temporaries on large maps
            flat_out[a:a + step] = xyz_to_working(self.to_xyz(flat_in[a:a + step]), space)
        return out

    def to_dict(self) -> dict:
        return {"format": CORRECTION_FORMAT, "version": 1, "method": self.method,
                "input": "scanner RGB albedo (white-calibrated pass value / s_z)",
                "output": "CIE XYZ, D65, CIE 1931 2° observer, perfect white Y = 1",
                "matrix": self.matrix.tolist(), **self.info}


def fit_correction(rgb, xyz, method="root-polynomial") -> ColourCorrection:
    """Fit a :class:`ColourCorrection` from measured scanner RGB (P, 3) to reference XYZ (P, 3)."""
    if method not in METHODS:
        raise ColourCorrectionError(f"unknown correction method {method!r}; choose one of {', '.join(METHODS)}")
    cs_method, degree = METHODS[method]
    kwargs = {"degree": degree} if cs_method == "Finlayson 2015" else {"terms": 3}
    with _quiet():
        M = matrix_colour_correction(np.asarray(rgb, float), np.asarray(xyz, float), method=cs_method, **kwargs)
    return ColourCorrection(method, np.asarray(M, dtype=np.float64))


# --------------------------------------------------------------------------- characterisation
@dataclass
class Characterisation:
    """Result of :func:`characterise`: the correction and its ΔE2000 figures (per patch: names,
    before, after, cross-validated), the measured RGB and where the chart was found."""

    correction: ColourCorrection
    names: tuple[str, ...]
    measured_rgb: np.ndarray
    reference: np.ndarray
    before: np.ndarray
    after: np.ndarray
    cross_validated: np.ndarray
    centres: np.ndarray
    located: str

    def summary(self) -> dict:
        stat = lambda d: {"mean": round(float(d.mean()), 3), "max": round(float(d.max()), 3)}  # noqa: E731
        return {"before": stat(self.before), "after": stat(self.after),
                "cross_validated": stat(self.cross_validated)}

    def table(self) -> str:
        """Per-patch ΔE2000 table, plain text."""
        lines = [f"{'#':>2} {'patch':<16} {'before':>7} {'after':>7} {'LOO':>7}"]
        for i, n in enumerate(self.names):
            lines.append(f"{i + 1:>2} {n:<16} {self.before[i]:7.2f} {self.after[i]:7.2f} {self.cross_validated[i]:7.2f}")
        s = self.summary()
        for key, label in (("mean", "mean"), ("max", "max")):
            lines.append(f"   {label:<16} {s['before'][key]:7.2f} {s['after'][key]:7.2f} {s['cross_validated'][key]:7.2f}")
        return "\n".join(lines)


def _cross_validate(rgb, xyz, method) -> np.ndarray:
    """Leave-one-out: each patch predicted by a correction fitted on the other patches."""
    out = np.empty_like(xyz)
    for i in range(len(rgb)):
        keep = np.arange(len(rgb)) != i
        out[i] = fit_correction(rgb[keep], xyz[keep], method).to_xyz(rgb[i:i + 1])[0]
    return out


def _chart_values(session, pass_index):
    from .session import open_pass
    passes = session.diffuse_passes if pass_index is None else [p for p in session.passes if p.index == pass_index]
    if not passes:
        raise ChartError(f"{session.root}: no pass {pass_index if pass_index is not None else '(diffuse)'} "
                         "to measure the chart in")
    p = passes[0]
    if session.channels != 3:
        raise ChartError(f"{p.file.name}: {session.channels} channel(s); characterisation needs RGB scans")
    values, clipped = open_pass(session, p).read()
    return values / np.float32(p.light.direction[2]), ~clipped, p


def characterise(session_dir, corners=None, method="root-polynomial", reference="BabelColor Average",
                 layout=COLORCHECKER_CLASSIC, pass_index=None, window=0.25) -> Characterisation:
    """Characterise a scanner from a session holding a scan of a ColorChecker.

    corners : centres of the four corner patches (see :func:`patch_centres`), (x, y) pixels, or
        None to locate the chart automatically (:func:`locate_chart`; of its candidate
        orientations, the one whose 3×3 fit has the smallest residual).
    window : half-size of the sampling window as a fraction of the patch pitch (0.25: the middle
        56 % of a 40 mm patch at 44.5 mm pitch).
    The first diffuse pass (or pass ``pass_index``) is used, divided by its lamp's s_z (the
    chart lies flat), i.e. the scanner's RGB albedo, as reconstruct's albedo.exr holds it.
    """
    from .session import load_session
    session = load_session(session_dir)
    rgb_img, valid, p = _chart_values(session, pass_index)
    names, xyz_ref = reference_xyz(reference)
    if len(names) != layout.patches:
        raise ChartError(f"reference {reference!r} has {len(names)} patches, the layout {layout.patches}")
    candidates = [np.asarray(corners, float)] if corners is not None else locate_chart(rgb_img, layout, valid)
    best = None
    for cand in candidates:
        centres = patch_centres(cand, layout)
        pitch = np.linalg.norm(centres[1] - centres[0])
        try:
            rgb, _ = measure_patches(rgb_img, centres, window * pitch, valid)
        except ChartError:
            if corners is not None:
                raise
            continue
        resid = np.linalg.norm(fit_correction(rgb, xyz_ref, "matrix").to_xyz(rgb) - xyz_ref)
        if best is None or resid < best[0]:
            best = (resid, centres, rgb)
    if best is None:
        raise ChartError("the chart outline was found but its patches could not be measured; give the "
                         "corner patch centres (--corners)")
    _, centres, rgb = best
    if not (rgb > 0).all():
        raise ChartError("a patch reads zero or below in some channel: the dark frame or exposure is wrong, "
                         "or the corners miss the chart")
    correction = fit_correction(rgb, xyz_ref, method)
    result = Characterisation(
        correction, names, rgb, xyz_ref,
        before=delta_e_2000(working_to_xyz(rgb, "rec709"), xyz_ref),
        after=delta_e_2000(correction.to_xyz(rgb), xyz_ref),
        cross_validated=delta_e_2000(_cross_validate(rgb, xyz_ref, method), xyz_ref),
        centres=centres, located="given corners" if corners is not None else "automatic")
    info = {"created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "reference": reference, "chart_session": str(session.root), "pass": p.file.name,
            "located": result.located,
            "corners_px": np.round(centres[_corner_ids(layout)], 2).tolist(),
            "delta_e_2000": {**result.summary(), "per_patch": [
                {"patch": n, "before": round(float(b), 3), "after": round(float(a), 3),
                 "cross_validated": round(float(c), 3)}
                for n, b, a, c in zip(names, result.before, result.after, result.cross_validated)]}}
    result.correction = ColourCorrection(method, correction.matrix, info)
    return result


# --------------------------------------------------------------------------- files
def write_correction(path, correction: ColourCorrection, force=False) -> Path:
    """Write a correction as JSON atomically; an existing file is replaced only with ``force``."""
    from .errors import OutputExistsError
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; choose another --out or pass --force to replace it")
    atomic_write_text(path, json.dumps(correction.to_dict(), indent=2) + "\n")
    return path


def load_correction(path) -> ColourCorrection:
    """Read a colour-correction JSON file; :class:`ColourCorrectionError` if it is not a valid one."""
    path = Path(path)
    if not path.is_file():
        raise ColourCorrectionError(f"{path}: colour-correction file not found; run `glossscan characterise` "
                                    "on a scan of a ColorChecker first")
    try:
        doc = json.loads(path.read_text("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ColourCorrectionError(f"{path}: not a readable JSON file ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != CORRECTION_FORMAT or doc.get("version") != 1:
        raise ColourCorrectionError(f"{path}: not a GlossScan colour correction (format "
                                    f"{CORRECTION_FORMAT!r}, version 1)")
    method = doc.get("method")
    if method not in METHODS:
        raise ColourCorrectionError(f"{path}: unknown method {method!r}; expected one of {', '.join(METHODS)}")
    try:
        M = np.array(doc["matrix"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise ColourCorrectionError(f"{path}: 'matrix' is missing or not numbers") from exc
    terms = _TERMS[METHODS[method][1]]
    if M.shape != (3, terms) or not np.isfinite(M).all():
        raise ColourCorrectionError(f"{path}: 'matrix' has shape {M.shape}, method {method} needs (3, {terms}) "
                                    "finite numbers")
    info = {k: v for k, v in doc.items() if k not in ("format", "version", "method", "matrix", "input", "output")}
    return ColourCorrection(method, M, info)


def session_correction(session) -> ColourCorrection | None:
    """The colour correction stored with a session: the file its session.json names under
    ``colour_correction``, else ``colour_correction.json`` in its folder, else None."""
    path = getattr(session, "colour_correction", None)
    if path is None and (session.root / CORRECTION_FILE).is_file():
        path = session.root / CORRECTION_FILE
    return None if path is None else load_correction(path)


def correction_for_maps(maps_dir) -> ColourCorrection | None:
    """The colour correction of a map set: ``colour_correction.json`` in the folder, else that of the
    session named in its ``report.json``, else None."""
    maps = Path(maps_dir)
    if (maps / CORRECTION_FILE).is_file():
        return load_correction(maps / CORRECTION_FILE)
    report = maps / "report.json"
    if report.is_file():
        try:
            session_dir = json.loads(report.read_text("utf-8")).get("session")
        except (OSError, json.JSONDecodeError):
            session_dir = None
        if session_dir and Path(session_dir).is_dir():
            from .session import load_session
            return session_correction(load_session(session_dir))
    return None

