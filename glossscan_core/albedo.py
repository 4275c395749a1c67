"""Albedo from the histogram peak of a homogeneous area (paper §3.1).

On a sheet of one material most pixels face the viewer, so the peak of the histogram of a
lamp pass is the value of a pixel with n = +z, which reads ρ·s_z (docs/conventions.md): the
albedo is the peak value divided by the lamp's cosine factor s_z.
"""
import numpy as np
from scipy.ndimage import gaussian_filter1d


def histogram_peak(values, bins=512, smoothing_bins=2.0):
    """Location of the highest peak of the histogram of ``values`` (1-D), sub-bin accurate.

    The histogram spans the 0.1–99.9 percentile range, is smoothed with a Gaussian of
    ``smoothing_bins`` bins, and the peak is refined by a parabola through its three bins.
    Returns NaN for an empty input.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        return float("nan")
    lo, hi = np.percentile(values, [0.1, 99.9])
    if hi - lo < 1e-9:
        return float(np.median(values))
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    counts = gaussian_filter1d(counts.astype(np.float64), smoothing_bins, mode="constant")
    i = int(np.argmax(counts))
    offset = 0.0
    if 0 < i < bins - 1:
        a, b, c = counts[i - 1], counts[i], counts[i + 1]
        denom = a - 2 * b + c
        if denom < 0:
            offset = 0.5 * (a - c) / denom
    width = edges[1] - edges[0]
    return float(edges[0] + (i + 0.5 + offset) * width)


def histogram_peak_albedo(image, light, mask=None, labels=None, bins=512):
    """Albedo per colour channel from a lamp pass by the histogram peak (paper §3.1).

    image: (H, W, C) float32 in docs/conventions.md units, taken under ``light`` (3,) unit vector.
    mask: (H, W) bool of pixels to use (e.g. not clipped). labels: optional (H, W) int region
    map; then one albedo per region is returned, shape (R, C) for R = labels.max() + 1,
    else shape (C,). Divides the peak by the lamp's cosine factor s_z.
    """
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = image[..., None]
    s_z = float(light[2])
    if s_z <= 0:
        raise ValueError("the lamp must be above the sheet (s_z > 0)")
    if mask is None:
        mask = np.ones(image.shape[:2], bool)
    if labels is None:
        return np.array([histogram_peak(image[..., c][mask], bins) for c in range(image.shape[2])]) / s_z
    out = np.full((int(labels.max()) + 1, image.shape[2]), np.nan)
    for r in range(out.shape[0]):
        m = mask & (labels == r)
        if m.any():
            out[r] = [histogram_peak(image[..., c][m], bins) for c in range(image.shape[2])]
    return out / s_z
