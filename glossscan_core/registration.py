"""Registration of passes to the first: at acquisition for every pass, and for rotate-and-rescan.

A sheet does not lie in exactly the same place for every pass, so acquisition registers every
pass to the reference pass (:func:`register_session`) and stores the map in session.json; the
estimators read the passes warped by it (:func:`register_passes`).

A pass whose session entry declares ``rotation_deg`` r ∈ {90, 180, 270} shows the sheet turned
counter-clockwise by r as seen from the sensor. It is turned back exactly (``np.rot90``), then
registered to the first pass at sub-pixel accuracy with an affine map of five parameters:
translation (2), a small rotation, and one scale per axis (a scanner carriage can be off by about
0.5 % along the scan; after the turn-back that is either image axis). Its light direction, given in
the scanner frame, becomes ``Pass.sheet_direction`` = R_z(−r)·s in the sheet frame, so that a
one-lamp scanner with the sheet turned four times yields four non-coplanar lights: N-light
photometric stereo (paper §4.2, generalised).

Different passes are lit from different directions, so their shading differs; registration uses
features shading does not move: the gradient magnitude of the *logarithm* of the image, in which an
albedo edge (the sheet's edges on the darker platen lid, printed fiducials, the print itself) is a
step of the same size under every light, while smooth shading gives small gradients. A phase
correlation of these feature maps gives the start (translation, whole pixels plus a parabolic
sub-pixel peak); a robust (soft-L1) Gauss–Newton refinement of the five parameters
(``scipy.optimize.least_squares``) on the strongest feature pixels finishes it.

Where the sheet lies on a darker platen lid its outline is a strong feature, but not a fixed one: the
cut edge facing the lamp is lit, the one facing away is shadowed and casts a shadow on the lid, so
between lights the outline moves. (Measured on the Cycles rotate-and-rescan renders of six sheets
placed within 0.19 px: fits on all features were 0.75–2.5 px off at the corners, at feature
correlations 0.8–0.99.) So the features *inside* the sheet, :data:`INTERIOR_ERODE_PX` within its
outline (print, fibres, fiducials), are tried first (``method`` "interior"); only when they do not
register reliably are all features used ("whole"), and both correlations are reported. Either kind
moves toward the light a little; an unturned pass under another light (the reflector pass) measures
by how much, and turned passes are corrected for it (:func:`light_bias`).

Coordinates are array (row, col) pixels. The map from a reference pixel p to the moving image is
``p' = c + A·(p − c) + t`` with c the image centre and A = R(θ)·diag(s_row, s_col).

Memory stays bounded whatever the sheet's size: a sheet of more than :data:`REGISTRATION_PIXELS`
is registered on every n-th row and column and its map scaled back to full resolution
(:func:`full_resolution`), and every turned or warped pass is computed band by band into an
anonymous temporary file (``TMPDIR``) that :class:`RegisteredPass` reads rows from.
"""
import math
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import fft, ndimage, optimize

from .errors import RegistrationError
from .image_rows import _FileRows
from .normals.photometric_stereo import grey
from .regions import otsu_threshold
from .session import Light

#: Gaussian blur (px) of the log image before its gradient: sets the capture range of the refinement.
FEATURE_BLUR_PX = 1.0
#: at most this many feature pixels enter the refinement (the strongest ones).
MAX_SAMPLES = 200_000
#: bounds of the refinement: shift from the phase-correlation start (px), angle (°), scale error
MAX_SHIFT_PX = 4.0
MAX_ANGLE_DEG = 2.0
MAX_SCALE_ERROR = 0.03
#: feature pixels weaker than this fraction of the strongest are left out (shading, not edges).
EDGE_FRACTION = 0.3
#: a stored registration that moves no pixel by this much (px) is not applied: resampling would only
#: blur (forward-model passes of a print with no placement error register to ≤ 0.05 px, measured)
MIN_WARP_PX = 0.1
#: below this correlation of reference and warped features the registration followed shading, not the
#: sheet (measured: sheets on the platen lid 0.93–0.999, a print filling the scan 0.75–0.84, uniform
#: bumps with no edges 0.29–0.47, a flat blank sheet ≈ 0; Cycles crumple on the lid 0.19–0.35)
MIN_FEATURE_CORRELATION = 0.6
#: the sheet's interior: this far (px) inside its outline on the lid (cut edges and their shadows left out)
INTERIOR_ERODE_PX = 4
#: an interior fit is trusted only above this correlation: inside the sheet no lid-to-sheet step dominates,
#: and albedo features (print) are the same under every light in the log domain while shading is not
#: (measured interior correlations: Cycles print 0.99–1.00; shading only — Cycles bumps, crumple, gold,
#: fibre, emboss 0.04–0.89, a forward-model bump 0.80–0.89 whose fits slid 0.7–2.5 px along its shading)
MIN_INTERIOR_CORRELATION = 0.95
#: a sheet is taken as lying on the lid when its median is this many times the lid's (measured on the
#: Cycles suite's first passes: sheets on the dark backing 4.1× (gold)–11.0×; sheets filling the scan
#: split into shading classes 1.01–1.60× apart)
MIN_LID_CONTRAST = 3.0
#: … and the lid around it covers at least this fraction of the scan
MIN_LID_FRACTION = 0.02
#: a sheet of more than this many pixels is registered on every n-th row and column, n the smallest
#: that leaves at most this many (the fit's features, correlations and samples are whole-image arrays)
REGISTRATION_PIXELS = 4_000_000
#: output pixels warped at a time onto a registered pass (bounds the coordinates and source rows held)
WARP_BAND_PIXELS = 1 << 20
#: pixels of a pass turned back at a time (a band of the file's rows is a band of the turned pass's columns)
TURN_BAND_PIXELS = 4 << 20


@dataclass(frozen=True)
class Affine:
    """``p' = c + A·(p − c) + t`` in (row, col) pixels, A = R(θ)·diag(scale_row, scale_col)."""

    shift_row: float = 0.0
    shift_col: float = 0.0
    angle_deg: float = 0.0
    scale_row: float = 1.0
    scale_col: float = 1.0

    @property
    def params(self):
        return np.array([self.shift_row, self.shift_col, self.angle_deg, self.scale_row, self.scale_col])

    def matrix(self):
        a = np.radians(self.angle_deg)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        return rot @ np.diag([self.scale_row, self.scale_col])

    def apply(self, points, centre):
        """Moving-image coordinates (…, 2) of reference pixels ``points`` (…, 2) (row, col)."""
        c = np.asarray(centre, dtype=np.float64)
        return c + (np.asarray(points, np.float64) - c) @ self.matrix().T + [self.shift_row, self.shift_col]

    def as_dict(self):
        return {"shift_row_px": round(self.shift_row, 4), "shift_col_px": round(self.shift_col, 4),
                "angle_deg": round(self.angle_deg, 5), "scale_row": round(self.scale_row, 6),
                "scale_col": round(self.scale_col, 6)}

    @classmethod
    def from_dict(cls, d):
        """The inverse of :meth:`as_dict` (session.json ``registration``; extra keys ignored)."""
        return cls(float(d["shift_row_px"]), float(d["shift_col_px"]), float(d["angle_deg"]),
                   float(d["scale_row"]), float(d["scale_col"]))

    def max_displacement_px(self, shape):
        """Largest |A·p − p| over the corners of an (H, W) image, px: how far the map moves any pixel."""
        h, w = shape[:2]
        corners = np.array([[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]], np.float64)
        return float(np.max(np.linalg.norm(self.apply(corners, (np.array([h, w]) - 1) / 2.0) - corners, axis=1)))


def unrotate(image, rotation_deg):
    """Turn a pass scanned with the sheet rotated by ``rotation_deg`` (counter-clockwise, 0/90/180/270)
    back into the sheet's orientation: exact ``np.rot90`` on the first two axes."""
    if rotation_deg % 90:
        raise RegistrationError(f"rotation {rotation_deg}° is not a multiple of 90°; give 0, 90, 180 or 270")
    return np.rot90(image, -(rotation_deg // 90) % 4, axes=(0, 1))


def rotate_direction(direction, rotation_deg):
    """R_z(rotation_deg)·s: a sheet-frame vector seen in the frame turned by ``rotation_deg`` (exact for 90° steps)."""
    a = np.radians(rotation_deg)
    c, s = np.cos(a), np.sin(a)
    if rotation_deg % 90 == 0:
        c, s = round(c), round(s)
    d = np.asarray(direction, dtype=np.float64)
    return np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)


def features(image, valid=None, blur_px=FEATURE_BLUR_PX):
    """Shading-invariant feature map (H, W) float32: |∇ G_blur * log(grey)|, 0 at invalid pixels.

    In the log domain an albedo step has the same height under every light, so the sheet's edges,
    fiducials and print register across lights; smooth shading gives weak gradients.
    """
    g = grey(image) if image.ndim == 3 else np.asarray(image, np.float32)
    step = max(1, int(np.sqrt(g.size / 4e6)))   # the floor's percentile from ≤ 4 Mpx
    positive = g[::step, ::step][g[::step, ::step] > 0]
    eps = max(float(np.percentile(positive, 1)) * 0.5 if positive.size else 1e-3, 1e-4)
    log = np.log(np.maximum(g, eps)).astype(np.float32)
    if valid is not None and not valid.all():
        log = np.where(valid, log, float(np.median(log[valid])) if valid.any() else 0.0)
    smooth = ndimage.gaussian_filter(log, blur_px)
    mag = np.hypot(ndimage.sobel(smooth, 0), ndimage.sobel(smooth, 1)).astype(np.float32) / 8.0
    if valid is not None and not valid.all():
        mag[ndimage.binary_dilation(~valid, iterations=int(np.ceil(3 * blur_px)) + 1)] = 0.0
    return mag


def sheet_interior(image, valid=None, erode_px=INTERIOR_ERODE_PX):
    """(H, W) bool: the sheet's pixels at least ``erode_px`` inside its outline on the darker platen lid,
    or None where no such sheet shows (it fills the scan, or the lid is not :data:`MIN_LID_CONTRAST`
    times darker). The sheet: the largest bright class (Otsu on grey; shadows on the lid fall in the
    lid's class) with its holes filled, so dark print inside it stays inside."""
    g = grey(image) if image.ndim == 3 else np.asarray(image, np.float32)
    step = max(1, int(np.sqrt(g.size / 4e6)))
    sample = g[::step, ::step][valid[::step, ::step]] if valid is not None else g[::step, ::step].ravel()
    if sample.size < 16 or not np.isfinite(sample).all() or sample.max() <= sample.min():
        return None
    bright = g > otsu_threshold(sample)
    labels, n = ndimage.label(bright)
    if n == 0:
        return None
    sheet = ndimage.binary_fill_holes(labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:])))
    lid = ~sheet if valid is None else ~sheet & valid
    if lid.mean() < MIN_LID_FRACTION or np.median(g[sheet]) < MIN_LID_CONTRAST * max(float(np.median(g[lid])), 1e-6):
        return None
    inside = ndimage.binary_erosion(sheet, iterations=int(erode_px), border_value=0)
    return inside if inside.any() else None


def phase_correlation(reference, moving, whitening=0.5):
    """Shift (row, col) with moving(p + shift) ≈ reference(p), whole pixels plus a parabolic sub-pixel
    peak, from the cross-power spectrum divided by its modulus to the power ``whitening`` (1: pure
    phase correlation; 0.5 keeps it robust to the shading features that differ between lights).

    No window: feature maps vanish on the flat platen lid at the border, and a window would weight
    down the sheet's edges, which are the features that register (measured: a Hann window sent the
    180° pass of a 152 px session 47 px off; without it every pass starts within 1 px).
    """
    # zero-padded to sizes with small prime factors, single precision, on every core: an A4 page
    # (7016 = 8·877 rows) took 10 s per correlation in numpy's double-precision FFT
    h, w = (fft.next_fast_len(n, real=True) for n in reference.shape)
    fa = fft.rfft2(np.asarray(reference - reference.mean(), np.float32), s=(h, w), workers=-1)
    fb = fft.rfft2(np.asarray(moving - moving.mean(), np.float32), s=(h, w), workers=-1)
    fb *= np.conj(fa)
    del fa
    fb /= np.maximum(np.abs(fb), np.float32(1e-12)) ** np.float32(whitening)
    corr = fft.irfft2(fb, s=(h, w), workers=-1)
    del fb
    peak = np.unravel_index(int(np.argmax(corr)), corr.shape)
    shift = []
    for axis, size in enumerate((h, w)):
        i = peak[axis]
        idx = [peak[0], peak[1]]
        values = []
        for d in (-1, 0, 1):
            idx[axis] = (i + d) % size
            values.append(corr[tuple(idx)])
        denom = values[0] - 2 * values[1] + values[2]
        frac = 0.5 * (values[0] - values[2]) / denom if denom < 0 else 0.0
        s = i + float(np.clip(frac, -0.5, 0.5))
        shift.append(s - size if s > size / 2 else s)
    return np.array(shift)


@dataclass
class Registration:
    """Result of :func:`register`: the affine map, its residuals and standard errors."""

    affine: Affine
    rms_residual: float            # RMS of the feature difference after the fit (feature units)
    rms_residual_start: float      # the same at the phase-correlation start
    displacement_se_px: float      # standard error of the displacement at the image corners, px
    residual_shift_px: float       # |shift| left between the warped features and the reference (check by phase correlation), px
    samples: int
    feature_correlation: float = 1.0  # Pearson correlation of reference and warped features at the samples
    #: which features registered: "interior" (inside the sheet, its outline left out) or "whole" (all)
    method: str = "whole"
    #: the correlation of the interior fit that was tried first and rejected (None: not tried)
    interior_correlation: float | None = None
    #: fitted on every ``subsample``-th row and column (:func:`full_resolution`); the figures in px are full-resolution px
    subsample: int = 1

    @property
    def reliable(self):
        """Whether the features agree after the fit (:data:`MIN_FEATURE_CORRELATION`; for an interior
        fit :data:`MIN_INTERIOR_CORRELATION`)."""
        least = MIN_INTERIOR_CORRELATION if self.method == "interior" else MIN_FEATURE_CORRELATION
        return bool(self.feature_correlation >= least and np.isfinite(self.displacement_se_px))

    def problem(self):
        """Why the registration is not to be trusted (a sentence), or None."""
        if self.reliable:
            return None
        if not np.isfinite(self.displacement_se_px):
            return "the fit is degenerate (too few features to pin all five parameters); add printed fiducials"
        tried = (f"; the features inside the sheet, tried first, correlate {self.interior_correlation:.2f}"
                 if self.interior_correlation is not None else "")
        return (f"its features correlate only {self.feature_correlation:.2f} with the reference's after the fit "
                f"(at least {MIN_FEATURE_CORRELATION} when the sheet's edges or print are what registered{tried}), so "
                "shading moved it; scan the sheet with some platen lid around it, or add printed fiducials")

    def as_dict(self):
        """JSON-ready (non-finite figures left out: session.json holds finite numbers only)."""
        d = {**self.affine.as_dict(), "rms_feature_residual": round(self.rms_residual, 6),
             "rms_feature_residual_start": round(self.rms_residual_start, 6),
             "displacement_se_px": round(self.displacement_se_px, 4),
             "residual_shift_px": round(self.residual_shift_px, 4), "samples": self.samples,
             "feature_correlation": round(self.feature_correlation, 4), "reliable": self.reliable,
             "method": self.method}
        if self.interior_correlation is not None:
            d["interior_feature_correlation"] = round(self.interior_correlation, 4)
        if self.subsample > 1:
            d["subsample"] = self.subsample
        return {k: v for k, v in d.items() if not isinstance(v, float) or np.isfinite(v)}


def register(reference, moving, reference_valid=None, moving_valid=None, max_samples=MAX_SAMPLES,
             reference_features=None, reference_interior=False, method=None):
    """Affine registration of ``moving`` onto ``reference`` (both already in the sheet's orientation).

    reference, moving: (H, W[, C]) calibrated images (any lights); *_valid: (H, W) bool;
    ``reference_features``: :func:`features` of the reference, and ``reference_interior``:
    :func:`sheet_interior` of it (None: no sheet on a lid), when registering several passes to it.
    Where both show a sheet on the lid, the features inside it are fitted first; when that fit is
    not reliable, all features are (the returned ``method`` says which, see the module docstring).
    ``method``: "interior" or "whole" fits those features only (None: as above; "interior" where
    no sheet on a lid shows falls back to "whole").
    Returns a :class:`Registration` whose ``affine`` maps reference pixels into ``moving``.
    Raises RegistrationError when the images hold no features to register on.
    """
    fr = features(reference, reference_valid) if reference_features is None else reference_features
    fm = features(moving, moving_valid)
    ir = sheet_interior(reference, reference_valid) if reference_interior is False else reference_interior
    im = sheet_interior(moving, moving_valid) if ir is not None else None
    tried = None
    if ir is not None and im is not None and method != "whole":
        fr_in, fm_in = fr * ir, fm * im
        if fr_in.max() > 0 and fm_in.max() > 0:
            inner = replace(_register_features(fr_in, fm_in, max_samples), method="interior")
            if inner.reliable or method == "interior":
                return inner
            tried = inner.feature_correlation
    return replace(_register_features(fr, fm, max_samples), method="whole", interior_correlation=tried)


def _register_features(fr, fm, max_samples=MAX_SAMPLES):
    """:func:`register` on the feature maps ``fr`` (reference) and ``fm`` (moving): phase-correlation
    start, bounded robust refinement of the five parameters, residuals and standard errors."""
    if fr.shape != fm.shape:  # a turned pass of a non-square sheet: pad/crop to the reference for the start
        pad = np.zeros_like(fr)
        hh, ww = min(fr.shape[0], fm.shape[0]), min(fr.shape[1], fm.shape[1])
        pad[:hh, :ww] = fm[:hh, :ww]
        fm_start = pad
    else:
        fm_start = fm
    strength = fr.ravel()
    if not np.isfinite(strength).all() or strength.max() <= 0:
        raise RegistrationError("the reference pass has no edges or marks to register on (a blank image); "
                                "scan the sheet with some of the platen lid around it, or add printed fiducials")
    shift = phase_correlation(fr, fm_start)
    centre = (np.array(fr.shape) - 1) / 2.0
    # strongest feature pixels of the reference (and their neighbourhood, for the slopes)
    count = min(max_samples, fr.size)
    threshold = np.partition(strength, fr.size - count)[fr.size - count] if count < fr.size else 0.0
    threshold = max(threshold, EDGE_FRACTION * float(strength.max()))
    mask = ndimage.binary_dilation(fr >= threshold, iterations=2)
    rows, cols = np.nonzero(mask)
    if rows.size > max_samples:
        pick = np.random.default_rng(0).choice(rows.size, max_samples, replace=False)
        rows, cols = rows[pick], cols[pick]
    points = np.stack([rows, cols], axis=1).astype(np.float64)
    target = fr[rows, cols].astype(np.float64)
    scale = float(np.sqrt(np.mean(target**2))) or 1.0

    def residual(x):
        a = Affine(*x)
        p = a.apply(points, centre)
        return (ndimage.map_coordinates(fm, p.T, order=1, mode="constant", cval=0.0) - target) / scale

    x0 = np.array([shift[0], shift[1], 0.0, 1.0, 1.0])
    start = residual(x0)
    # bounded to what the model is for: placement within a few pixels of the start, a small turn, a
    # carriage scale error of a few per cent (unbounded, shading features pulled a 24 px sheet to scale 0.32)
    lower = [x0[0] - MAX_SHIFT_PX, x0[1] - MAX_SHIFT_PX, -MAX_ANGLE_DEG, 1 - MAX_SCALE_ERROR, 1 - MAX_SCALE_ERROR]
    upper = [x0[0] + MAX_SHIFT_PX, x0[1] + MAX_SHIFT_PX, MAX_ANGLE_DEG, 1 + MAX_SCALE_ERROR, 1 + MAX_SCALE_ERROR]
    fit = optimize.least_squares(residual, x0, loss="soft_l1", f_scale=0.5, x_scale=[1, 1, 0.1, 1e-3, 1e-3],
                                 diff_step=[1e-3, 1e-3, 1e-3, 1e-5, 1e-5], max_nfev=200, bounds=(lower, upper))
    affine = Affine(*fit.x)
    r = fit.fun
    dof = max(r.size - 5, 1)
    try:
        cov = np.linalg.inv(fit.jac.T @ fit.jac) * float(r @ r) / dof
    except np.linalg.LinAlgError:
        cov = np.full((5, 5), np.inf)
    # displacement standard error at the corners: J_p · cov · J_pᵀ
    se = 0.0
    for corner in ([0, 0], [0, fr.shape[1] - 1], [fr.shape[0] - 1, 0], [fr.shape[0] - 1, fr.shape[1] - 1]):
        jp = np.zeros((2, 5))
        eps = np.array([1e-3, 1e-3, 1e-3, 1e-6, 1e-6])
        for i in range(5):
            d = np.zeros(5)
            d[i] = eps[i]
            jp[:, i] = (Affine(*(fit.x + d)).apply(corner, centre) - Affine(*fit.x).apply(corner, centre)) / eps[i]
        with np.errstate(invalid="ignore", over="ignore"):
            var = float(np.trace(jp @ cov @ jp.T))
        se = max(se, float(np.sqrt(max(var, 0.0))) if np.isfinite(var) else np.inf)
    warped = warp(fm, affine, fr.shape)
    left = phase_correlation(fr, warped)
    moved = r * scale + target
    correlation = float(np.corrcoef(moved, target)[0, 1]) if moved.std() > 0 and target.std() > 0 else 0.0
    return Registration(affine, float(np.sqrt(np.mean(r**2))) * scale, float(np.sqrt(np.mean(start**2))) * scale,
                        se, float(np.hypot(*left)), int(points.shape[0]), correlation)


def warp(image, affine, shape, order=1, cval=0.0, band_rows=512):
    """``image`` resampled onto the reference grid of ``shape`` (H, W): out(p) = image(A·p) (bilinear),
    in bands of ``band_rows`` rows so the coordinate arrays stay small on a full-page scan."""
    h, w = shape[:2]
    centre = (np.array([h, w]) - 1) / 2.0
    out = np.empty((h, w) + image.shape[2:], np.float32)
    cc = np.arange(w, dtype=np.float64)
    for a in range(0, h, band_rows):
        b = min(a + band_rows, h)
        rr = np.arange(a, b, dtype=np.float64)
        p = affine.apply(np.stack(np.broadcast_arrays(rr[:, None], cc[None, :]), axis=-1), centre)
        coords = [p[..., 0], p[..., 1]]
        if image.ndim == 2:
            out[a:b] = ndimage.map_coordinates(image, coords, order=order, mode="constant", cval=cval)
        else:
            for c in range(image.shape[2]):
                out[a:b, :, c] = ndimage.map_coordinates(image[..., c], coords, order=order, mode="constant", cval=cval)
    return out


def warp_valid(valid, affine, shape):
    """Validity of the warped pixels: every pixel of the bilinear footprint valid and inside the image."""
    v = warp(valid.astype(np.float32), affine, shape, order=1, cval=0.0)
    return v > 1 - 1e-4


def subsample_step(shape):
    """Every how many rows and columns an (H, W) sheet is registered on: 1 up to
    :data:`REGISTRATION_PIXELS`, else the smallest n that leaves at most that many."""
    pixels = shape[0] * shape[1]
    return 1 if pixels <= REGISTRATION_PIXELS else math.ceil(math.sqrt(pixels / REGISTRATION_PIXELS))


def full_resolution(result, step, sub_shape, shape):
    """:class:`Registration` ``result``, fitted on ``image[::step, ::step]`` (``sub_shape``), as the
    map of the full-resolution (H, W) ``shape``: with P = step·p, t = step·t′ + (I − A)(step·c′ − c)
    for the centres c′, c of the two grids; A unchanged; the standard error and remaining shift in full px."""
    if step == 1:
        return result
    a = result.affine
    sub_centre = (np.array(sub_shape[:2], np.float64) - 1) / 2.0
    centre = (np.array(shape[:2], np.float64) - 1) / 2.0
    t = step * np.array([a.shift_row, a.shift_col]) + (np.eye(2) - a.matrix()) @ (step * sub_centre - centre)
    return replace(result, affine=Affine(float(t[0]), float(t[1]), a.angle_deg, a.scale_row, a.scale_col),
                   displacement_se_px=result.displacement_se_px * step,
                   residual_shift_px=result.residual_shift_px * step, subsample=step)


class _ScratchRows(_FileRows):
    """An (H, W, C) image in an anonymous temporary file (``TMPDIR``, gone when closed or when the
    process ends), written once by blocks and read by rows (``rows[a:b]``, steps included) with
    positional reads, so nothing of it stays resident. ``origin``: the pass file it is made from
    (named in messages). It stays in the process that made it: a pickled copy cannot read."""

    def __init__(self, origin, shape, dtype):
        super().__init__(Path(origin), tuple(shape), dtype, None)
        self._bytes = int(np.prod(shape)) * self.dtype.itemsize
        try:
            spill = tempfile.TemporaryFile(prefix="glossscan-registered-")   # noqa: SIM115 (kept until close)
        except OSError as exc:
            raise self._no_room(exc) from None
        self._decoded = (spill, self.dtype, shape[2])

    def _no_room(self, exc):
        return RegistrationError(
            f"cannot write the turned or registered copy of {self.path.name} ({self._bytes / 1e6:.0f} MB) in "
            f"{tempfile.gettempdir()} ({exc.strerror or exc}); set TMPDIR to a folder on a disk with room")

    def write(self, row, col, block):
        """Write ``block`` (h, w, C) with its corner at (``row``, ``col``): one write when it spans
        whole rows, else one per row."""
        _, w, c = self.shape
        block = np.ascontiguousarray(block, self.dtype).reshape(block.shape[0], block.shape[1], c)
        pixel = c * self.dtype.itemsize
        fd = self._decoded[0].fileno()
        try:
            if block.shape[1] == w:
                _write_all(fd, memoryview(block.reshape(-1).view(np.uint8)), row * w * pixel)
            else:
                for i in range(block.shape[0]):
                    _write_all(fd, memoryview(block[i].reshape(-1).view(np.uint8)), ((row + i) * w + col) * pixel)
        except OSError as exc:
            raise self._no_room(exc) from None

    def _read(self, a, b):
        rows = self._read_decoded(a, b)
        if rows is None:
            raise RegistrationError(f"the registered copy of {self.path.name} was made in another process; "
                                    "register the passes again in this one (register_passes)")
        return rows


def _write_all(fd, data, offset):
    done = 0
    while done < len(data):
        done += os.pwrite(fd, data[done:], offset + done)


class RegisteredPass:
    """A pass turned back and warped onto the first pass's grid; ``read(rows)`` like a PassReader.

    values: (H, W, C) float32 and clipped: (H, W, 1) bool, either arrays or the scratch files that
    :func:`register_passes` writes (read back by rows: a band read holds that band)."""

    def __init__(self, values, clipped):
        self._values, self._clipped = values, clipped

    @property
    def shape(self):
        return self._values.shape

    def read(self, rows=slice(None)):
        clipped = self._clipped[rows]
        return self._values[rows], clipped.reshape(clipped.shape[:2])

    def close(self):
        """Release the scratch files (their disk space)."""
        for part in (self._values, self._clipped):
            if isinstance(part, _ScratchRows):
                part.close()


def file_shape(session, p):
    """(rows, columns) of pass ``p``'s files: the session's, swapped for a pass turned by 90° or 270°."""
    return (session.width, session.height) if p.rotation in (90, 270) else (session.height, session.width)


def _turns(rotation):
    """np.rot90's k that turns a pass scanned at ``rotation`` back (:func:`unrotate`)."""
    return -(rotation // 90) % 4


def turned_pass(reader, p, shape, channels):
    """Pass ``p`` (read through ``reader``, its files (rows, columns) = ``shape``) turned back
    (:func:`unrotate`) into a :class:`RegisteredPass` on scratch files, :data:`TURN_BAND_PIXELS` at a
    time: a band of the file's rows is a band of rows (180°) or of columns (90°, 270°) of the turned pass."""
    hs, ws = shape
    k = _turns(p.rotation)
    turned = (ws, hs) if k % 2 else (hs, ws)
    values = _ScratchRows(p.file, (*turned, channels), np.float32)
    clipped = _ScratchRows(p.file, (*turned, 1), bool)
    band = max(1, TURN_BAND_PIXELS // ws)
    for a in range(0, hs, band):
        b = min(a + band, hs)
        v, c = _read_checked(reader, p, slice(a, b), ws)
        # where file rows a … b − 1 land: rot90 k=1 puts file row j in column j, k=3 in column hs − 1 − j
        at = {0: (a, 0), 1: (0, a), 2: (hs - b, 0), 3: (0, hs - b)}[k]
        values.write(*at, unrotate(v, p.rotation))
        clipped.write(*at, unrotate(c, p.rotation)[..., None])
    return RegisteredPass(values, clipped)


def _read_checked(reader, p, rows, width):
    v, c = reader.read(rows)
    if v.shape[1] != width:
        raise RegistrationError(f"{p.file.name} reads {v.shape[1]} px wide where the session asks for {width}; "
                                "the file changed since the session was loaded")
    return v, c


def warped_pass(source, p, source_shape, channels, affine, shape, order=1, cval=0.0):
    """``source`` (a reader of (rows, columns) = ``source_shape``, in the sheet's orientation) warped
    by ``affine`` onto the (H, W) ``shape`` as :func:`warp` and :func:`warp_valid` do, equal to them,
    into a :class:`RegisteredPass` on scratch files: :data:`WARP_BAND_PIXELS` output pixels at a
    time, each band reading only the source rows its coordinates fall between (and one either side)."""
    h, w = shape[:2]
    hs, ws = source_shape
    centre = (np.array([h, w]) - 1) / 2.0
    values = _ScratchRows(p.file, (h, w, channels), np.float32)
    clipped = _ScratchRows(p.file, (h, w, 1), bool)
    band = max(1, WARP_BAND_PIXELS // w)
    cc = np.arange(w, dtype=np.float64)
    for a in range(0, h, band):
        b = min(a + band, h)
        rr = np.arange(a, b, dtype=np.float64)
        q = affine.apply(np.stack(np.broadcast_arrays(rr[:, None], cc[None, :]), axis=-1), centre)
        r0 = min(max(int(np.floor(q[..., 0].min())) - 1, 0), hs)
        r1 = max(min(int(np.floor(q[..., 0].max())) + 3, hs), r0)
        if r1 == r0:      # the band maps wholly outside the source: cval, invalid, as warp gives
            values.write(a, 0, np.full((b - a, w, channels), cval, np.float32))
            clipped.write(a, 0, np.ones((b - a, w, 1), bool))
            continue
        v, c = _read_checked(source, p, slice(r0, r1), ws)
        # the source's rows from r0: q − r0 is exact (an integer below q), so the weights are warp's own
        coords = [q[..., 0] - r0 if r0 else q[..., 0], q[..., 1]]
        out = np.empty((b - a, w, channels), np.float32)
        for ch in range(channels):
            out[..., ch] = ndimage.map_coordinates(v[..., ch], coords, order=order, mode="constant", cval=cval)
        values.write(a, 0, out)
        inside = ndimage.map_coordinates((~c).astype(np.float32), coords, order=1, mode="constant", cval=0.0)
        clipped.write(a, 0, ~(inside > 1 - 1e-4)[..., None])
    return RegisteredPass(values, clipped)


def sheet_sample(reader, p, shape, step, rows_a_read=None):
    """(values, clipped) of pass ``p`` turned back, every ``step``-th row and column:
    ``unrotate(whole)[::step, ::step]`` exactly, read through ``reader`` (files (rows, columns) =
    ``shape``) a few strided rows at a time, so it holds little more than its result."""
    hs, ws = shape
    k = _turns(p.rotation)
    # the turn reverses the file's columns (k = 1), rows (k = 3) or both (k = 2): start those where
    # the turned grid's row and column 0 lie
    r0 = (hs - 1) % step if k in (2, 3) else 0
    c0 = (ws - 1) % step if k in (1, 2) else 0
    picked = range(r0, hs, step)
    chunk = rows_a_read or max(1, TURN_BAND_PIXELS // ws)
    values = clipped = None
    for i in range(0, len(picked), chunk):
        part = picked[i:i + chunk]
        v, c = _read_checked(reader, p, slice(part.start, part.stop, part.step), ws)
        if values is None:
            values = np.empty((len(picked), len(range(c0, ws, step)), v.shape[2]), np.float32)
            clipped = np.empty(values.shape[:2], bool)
        values[i:i + len(part)], clipped[i:i + len(part)] = v[:, c0::step], c[:, c0::step]
    return unrotate(values, p.rotation), unrotate(clipped, p.rotation)


def sheet_frame_session(session):
    """The session with every pass's light in the sheet frame (``Pass.sheet_direction``) and
    rotation 0: what the estimators see once the rotated passes are turned back and registered."""
    passes = tuple(replace(p, light=Light(_readonly(p.sheet_direction), p.light.intensity, p.light.name),
                           rotation=0) if p.rotation else p for p in session.passes)
    return replace(session, passes=passes)


def _readonly(a):
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def reference_pass(session):
    """The pass every other one is registered to: the first unrotated pass, else the first pass."""
    return next((p for p in session.passes if not p.rotation), session.passes[0])


@dataclass(frozen=True)
class RegistrationPlan:
    """What :func:`register_passes` will do with a session's passes, decided from session.json alone.

    reference: the pass every other one is put onto (:func:`reference_pass`); stored: passes warped by
    the map acquisition stored in session.json; computed: turned passes without one, registered on
    reading. Every turned pass (``rotation`` ≠ 0) is turned back exactly first."""

    reference: object
    stored: tuple = ()
    computed: tuple = ()

    def describe(self, session):
        """One line per turned or registered pass, for ``glossscan info`` (none when there is none)."""
        lines = []
        for p in session.passes:
            steps = [f"turned back by {p.rotation}°"] if p.rotation else []
            steps += ["warped by the registration stored in session.json"] if p in self.stored else []
            steps += ["registered on reading (none stored)"] if p in self.computed else []
            if steps:
                lines.append(f"  {_relative(session, p.file)}: {', then '.join(steps)}")
        head = f"registration: onto {_relative(session, self.reference.file)} (the reference pass)"
        return [head, *lines] if lines else []


def plan_registration(session):
    """The :class:`RegistrationPlan` of ``session`` (as loaded, scanner frame), without reading pixels.

    Raises RegistrationError when a stored registration is to another pass than the reference: the
    stored maps then no longer fit (a pass was added, removed or reordered since acquisition).
    """
    reference = reference_pass(session)
    ref_name = _relative(session, reference.file)
    for p in session.passes:
        if p is not reference and p.registration and p.registration["reference"] != ref_name:
            raise RegistrationError(
                f"passes[{p.index}] ({_relative(session, p.file)}): its registration in session.json is to "
                f"{p.registration['reference']}, but the reference pass is {ref_name} (the first unturned pass); "
                "remove the stale registration entries (they are recomputed for turned passes) or restore "
                "session.json")
    others = [p for p in session.passes if p is not reference]
    return RegistrationPlan(reference, tuple(p for p in others if p.registration),
                            tuple(p for p in others if p.rotation and not p.registration))


def _sheet_view(reader, p):
    """(values, clipped) of pass ``p`` in the sheet's orientation (turned back), read whole."""
    values, clipped = reader.read(slice(None))
    return unrotate(values, p.rotation), unrotate(clipped, p.rotation)


def _fit_view(session, reader, p, step):
    """What the fit registers of pass ``p``: the whole pass turned back (``step`` 1), or every
    ``step``-th row and column of it (:func:`sheet_sample`)."""
    return _sheet_view(reader, p) if step == 1 else sheet_sample(reader, p, file_shape(session, p), step)


def _relative(session, path):
    return path.relative_to(session.root).as_posix()


def _sheet_shape(session, reference):
    """(H, W) of the sheet's grid, the reference pass's turned back."""
    return (session.width, session.height) if reference.rotation in (90, 270) else (session.height, session.width)


def register_session(session, readers):
    """Register every pass of ``session`` to :func:`reference_pass`, as acquisition does.

    session: as loaded (scanner frame); readers: {pass index: PassReader}. Returns
    {pass file (relative): session.json ``registration`` entry} — the reference's file, the pass's
    rotation, the affine (:meth:`Affine.as_dict`) and its residuals. Raises RegistrationError when a
    pass has no features to register on. A sheet above :data:`REGISTRATION_PIXELS` is fitted on a
    subsample (:func:`subsample_step`, :func:`full_resolution`).
    """
    reference = reference_pass(session)
    shape = _sheet_shape(session, reference)
    step = subsample_step(shape)
    ref_values, ref_clipped = _fit_view(session, readers[reference.index], reference, step)
    ref_features = features(ref_values, ~ref_clipped)
    ref_interior = sheet_interior(ref_values, ~ref_clipped)
    entries, problems = {}, {}
    for p in session.passes:
        if p is reference:
            continue
        values, clipped = _fit_view(session, readers[p.index], p, step)
        reg = register(ref_values, values, ~ref_clipped, ~clipped, reference_features=ref_features,
                       reference_interior=ref_interior)
        del values, clipped
        reg = full_resolution(reg, step, ref_values.shape, shape)
        if reg.reliable:
            entries[p.index] = {"reference": _relative(session, reference.file), **reg.as_dict()}
        else:
            problems[_relative(session, p.file)] = f"not registered to {_relative(session, reference.file)}: {reg.problem()}"
    return entries, problems


#: a pass estimates the light's bias (:func:`light_bias`) only where its light's part in the sheet's plane
#: differs from the reference's by at least this much (the bias per unit is divided by it)
MIN_BIAS_BASELINE = 0.25


def bias_helper(session, plan):
    """The pass that measures the features' light bias for ``plan`` (:func:`light_bias`), or None: the
    first pass other than the reference that is neither turned nor registered (so it lies where the
    reference lies) and whose light differs from the reference's by MIN_BIAS_BASELINE in the sheet's plane."""
    ref = plan.reference.sheet_direction[:2]
    for p in session.passes:
        if (p is not plan.reference and not p.rotation and p not in plan.stored
                and np.linalg.norm(p.sheet_direction[:2] - ref) >= MIN_BIAS_BASELINE):
            return p
    return None


def light_bias(session, readers, reference, helper, ref_view, step, shape, method):
    """How far the registration features move toward the light: px per unit of the light's part in the
    sheet's plane, measured on ``helper``, which lies where the reference lies (dict: ``px_per_unit``,
    the helper and its fit; None where that fit is not reliable).

    The features are not fixed on the sheet: a shading gradient peaks toward the lamp, a cut edge facing
    it is lit and the one facing away casts a shadow on the lid, so under a light whose direction in the
    sheet's plane is s the features move by b·s (b px per unit; rows run down −y, so by b·(−s_y, s_x) in
    (row, col)). Between a turned pass and the reference that is a false shift of b·Δs (measured on the
    Cycles rotate-and-rescan renders: whole-feature fits 0.6–2.2 px off where the sheets were placed
    within 0.15 px; their false shifts follow b·Δs with one b per sheet, 0.75–1.44 px). The helper's
    fit, with the same features (``method``), is that false shift alone: b = its least squares along Δs.
    """
    values, clipped = _fit_view(session, readers[helper.index], helper, step)
    fit = full_resolution(register(ref_view[0], values, ~ref_view[1], ~clipped, method=method), step,
                          ref_view[0].shape, shape)
    if not fit.reliable or fit.method != method:
        return None
    b = bias_per_unit(fit.affine, helper.sheet_direction, reference.sheet_direction)
    return {"pass": _relative(session, helper.file), "px_per_unit": b, "method": method,
            "helper_shift_px": [round(fit.affine.shift_row, 4), round(fit.affine.shift_col, 4)]}


def _bias_direction(direction, reference_direction):
    """(row, col) px per unit of b between passes lit from these sheet-frame directions: (−Δs_y, Δs_x)."""
    d = np.asarray(direction, np.float64) - np.asarray(reference_direction, np.float64)
    return np.array([-d[1], d[0]])


def bias_per_unit(affine, direction, reference_direction):
    """b (px per unit, :func:`light_bias`) from the fit ``affine`` of a pass that lies where the reference
    lies, lit from ``direction`` (sheet frame): the least squares of its shift along (−Δs_y, Δs_x)."""
    v = _bias_direction(direction, reference_direction)
    return float(np.dot([affine.shift_row, affine.shift_col], v) / np.dot(v, v))


def remove_light_bias(affine, px_per_unit, direction, reference_direction):
    """``affine`` less the false shift b·(−Δs_y, Δs_x) of features lit from ``direction`` against the reference's."""
    bias = px_per_unit * _bias_direction(direction, reference_direction)
    return replace(affine, shift_row=float(affine.shift_row - bias[0]), shift_col=float(affine.shift_col - bias[1]))


def register_passes(session, readers, plan=None):
    """Turn back every rotated pass and put every registered pass onto the reference pass's grid.

    session: as loaded (lights in the scanner frame); readers: {pass index: PassReader}. A pass
    whose session entry carries a ``registration`` (written at acquisition) is warped by it; a
    rotated pass without one is registered now (:func:`register`, on a subsample above
    :data:`REGISTRATION_PIXELS`); where that fit is not reliable the pass is only turned back. A
    stored map that moves no pixel by :data:`MIN_WARP_PX` or more is not applied: resampling would
    only blur. Turned and warped passes are computed band by band into scratch files in ``TMPDIR``
    (:func:`turned_pass`, :func:`warped_pass`: about one float32 copy of the pass each on disk, a
    band in memory). Returns (readers with :class:`RegisteredPass` objects where a pass was turned or
    warped, report dict per pass file). plan: the session's :class:`RegistrationPlan`, if already
    made (it is, for reconstruct).
    """
    plan = plan or plan_registration(session)
    reference = plan.reference
    todo = [p for p in session.passes if p in plan.stored or p in plan.computed]
    if not todo and not reference.rotation:
        return readers, {}
    shape = _sheet_shape(session, reference)
    step = subsample_step(shape)
    channels = session.channels
    ref_view = None  # read only when a pass must be registered here
    out = dict(readers)
    if reference.rotation:
        out[reference.index] = turned_pass(readers[reference.index], reference, file_shape(session, reference),
                                           channels)
    report = {}
    helper = bias_helper(session, plan)
    bias_by_method = {}
    for p in todo:
        name = _relative(session, p.file)
        if p in plan.stored:
            affine = Affine.from_dict(p.registration)
            entry = {"source": "session.json", "rotation_deg": p.rotation, **p.registration}
            if not p.rotation and affine.max_displacement_px(shape) < MIN_WARP_PX:
                report[name] = {**entry, "applied": False}
                continue
        else:
            if ref_view is None:
                ref_view = _fit_view(session, readers[reference.index], reference, step)
            values, clipped = _fit_view(session, readers[p.index], p, step)
            reg = full_resolution(register(ref_view[0], values, ~ref_view[1], ~clipped), step, ref_view[0].shape, shape)
            del values, clipped
            if reg.method not in bias_by_method:      # measured once per kind of features
                bias_by_method[reg.method] = None if helper is None else light_bias(
                    session, readers, reference, helper, ref_view, step, shape, reg.method)
            bias = bias_by_method[reg.method]
            entry = {"source": "computed", "rotation_deg": p.rotation, "reference": _relative(session, reference.file),
                     **reg.as_dict()}
            if bias is not None:
                reg = replace(reg, affine=remove_light_bias(reg.affine, bias["px_per_unit"], p.sheet_direction,
                                                            reference.sheet_direction))
                entry.update({**reg.affine.as_dict(), "light_bias": {**bias, "px_per_unit": round(bias["px_per_unit"], 4)}})
            affine = reg.affine
            if not reg.reliable:
                # as at acquisition, a fit that followed shading is not applied: the pass is only turned back
                # (Cycles crumple: fits 1.5–2.5 px off, the sheet within 0.19 px; normals 1.88° applied, 1.27° not)
                entry["warning"] = f"{name} is not registered, only turned back: {reg.problem()}"
                out[p.index] = turned_pass(readers[p.index], p, file_shape(session, p), channels)
                report[name] = {**entry, "applied": False}
                continue
        source, source_shape = readers[p.index], file_shape(session, p)
        if p.rotation:
            source = turned_pass(source, p, source_shape, channels)
            source_shape = source.shape[:2]
        out[p.index] = warped_pass(source, p, source_shape, channels, affine, shape)
        if source is not readers[p.index]:
            source.close()
        report[name] = {**entry, "applied": True}
    return out, report
