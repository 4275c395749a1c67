"""Height from a normal map by least-squares integration (a DCT Poisson solver), whole or in bands.

The gradient field of the normals, p = ∂z/∂x = −n_x/n_z and q = ∂z/∂y = −n_y/n_z (sheet frame
of docs/conventions.md, y up the image), is integrated by solving the Poisson equation ∇²z = ∂p/∂x +
∂q/∂y with Neumann boundaries by the discrete cosine transform (Simchony, Chellappa & Shao,
IEEE PAMI 12(5), 1990), which, unlike Frankot–Chellappa's FFT, does not assume the sheet is
periodic.

A sheet too large to hold is integrated in full-width bands of rows (:func:`height_bands`): the
low frequencies come from one global solve on a coarse grid of block means, the rest from a
solve of each band with its overlap, blended across the seams — the two-level (coarse global,
fine local) decomposition of domain-decomposition solvers (Smith, Bjørstad & Gropp, *Domain
Decomposition*, Cambridge University Press, 1996).
"""
import math

import numpy as np
from scipy import fft

from ..errors import SessionError
from ..geometry import gradients_from_normals

#: rows each band of :func:`height_bands` reads above and below its own rows, and blends over
BAND_OVERLAP_ROWS = 32
#: most cells of the coarse grid that carries the low frequencies of a banded integration
COARSE_PIXELS = 4_000_000


def _solve_poisson(div, weight_x=1.0, weight_y=1.0):
    """z (H, W), mean 0, with weight_x·∂²z/∂x² + weight_y·∂²z/∂y² = div on the 5-point stencil, Neumann boundaries.

    Solved by the DCT-II, whose basis diagonalises the Neumann Laplacian; ``div`` is overwritten.
    """
    h, w = div.shape
    d = fft.dctn(div, type=2, norm="ortho", workers=-1, overwrite_x=True)
    del div
    ky = 2.0 * np.cos(np.pi * np.arange(h, dtype=d.dtype) / h) - 2.0
    kx = 2.0 * np.cos(np.pi * np.arange(w, dtype=d.dtype) / w) - 2.0
    if weight_x != 1.0 or weight_y != 1.0:
        kx *= weight_x
        ky *= weight_y
    with np.errstate(divide="ignore", invalid="ignore"):   # the mean (0, 0) has a zero divisor
        for a in range(0, h, 256):   # d / (ky + kx) in bands: no full-size denominator
            d[a:a + 256] /= ky[a:a + 256, None] + kx[None, :]
    d[0, 0] = 0.0
    return fft.idctn(d, type=2, norm="ortho", workers=-1, overwrite_x=True)


def _subsample_median(z):
    """The median of ``z`` on a grid of at most about 512 × 512 of its pixels: the sheet's base plane."""
    h, w = z.shape
    return np.median(z[:: max(1, h // 512), :: max(1, w // 512)])


def integrate_gradients(p, q):
    """Height in pixel units from gradients p = ∂z/∂x, q = ∂z/∂y (H, W).

    Rows run down the image, so the row-wise derivative is −q. The result has median 0
    (the sheet's base plane), float32. The mean gradient's plane is taken out before the solve and
    added back after it: the float32 DCT then carries no tilt, whose rounding otherwise swamps the
    lowest frequencies (`benchmarks/height.py` prints the error against the true surface of a
    tilted A4 sheet at 600 dpi).
    """
    p = np.asarray(p, np.float32)
    q = np.asarray(q, np.float32)
    h, w = p.shape
    p_mean, q_mean = (float(g.mean(dtype=np.float64)) if g.size else 0.0 for g in (p, q))
    p = p - np.float32(p_mean)
    q = q - np.float32(q_mean)
    # Divergence of the gradient field on the 5-point stencil with Neumann boundaries: the
    # gradients on the cell faces are averages of the two pixel-centre values, each face flux
    # added to the pixel on one side and taken from the other. ∂z per column step is p,
    # per row step −q (rows go down, y goes up).
    div = np.zeros((h, w), np.float32)
    face = p[:, 1:] + p[:, :-1]
    face *= np.float32(0.5)
    div[:, :-1] += face
    div[:, 1:] -= face
    face = q[1:, :] + q[:-1, :]
    face *= np.float32(-0.5)
    div[:-1, :] += face
    div[1:, :] -= face
    del face
    z = _solve_poisson(div).astype(np.float32, copy=False)
    z += (p_mean * np.arange(w)).astype(np.float32)[None, :]
    z -= (q_mean * np.arange(h)).astype(np.float32)[:, None]
    z -= np.float32(_subsample_median(z))
    return z


def _check_pitch(pitch, peak):
    """Raise SessionError unless ``pitch`` (mm) is finite, positive and keeps ``peak`` (px) · pitch in float32's range."""
    f32 = np.finfo(np.float32)
    if not (np.isfinite(pitch) and f32.tiny <= pitch <= f32.max / max(peak, 1.0)):
        raise SessionError(f"a pixel pitch of {pitch:g} mm ({25.4 / pitch if pitch else float('inf'):g} dpi) gives "
                           "heights outside a float32 map's range; give the scan's true dpi in session.json")


def height_from_normals(normal, pixel_pitch_mm, min_nz=0.05):
    """Height map in millimetres, float32, from unit normals (H, W, 3) and the pixel pitch (25.4/dpi mm).

    Integrated in pixel units, then scaled by the pitch; raises SessionError when the pitch is not
    finite and positive or the heights in millimetres would leave float32's range (an absurd dpi).
    """
    pitch = float(pixel_pitch_mm)
    p, q = gradients_from_normals(normal, min_nz)
    z = integrate_gradients(p, q)
    _check_pitch(pitch, float(max(z.max(), -z.min())) if z.size else 0.0)
    z *= np.float32(pitch)
    return z


# --------------------------------------------------------------------------- banded integration

class _Bands:
    """The bands, windows and coarse blocks of a banded integration of an (H, W) field.

    Band k owns rows [k·band_rows, (k+1)·band_rows) and is solved on a window of
    min(H, band_rows + 2·overlap) rows around them; consecutive bands are blended over the overlap
    rows centred on their seam. The coarse grid's blocks have edges at ⌊i·H/Hc⌋ (rows) and
    ⌊j·W/Wc⌋ (columns): sizes differ by at most one pixel, so the block centres are uniform to half a
    pixel at the mean spacing H/Hc, W/Wc. Blocks are at most overlap/2 rows tall, so that every block
    row and its two neighbours lie in one window, about overlap/4 rows or more from its edges inside the
    sheet (``band_of_block_row``: the window farthest).
    """

    def __init__(self, height, width, band_rows, overlap, coarse_pixels):
        for name, value, least in (("height", height, 1), ("width", width, 1), ("band_rows", band_rows, 2),
                                   ("overlap", overlap, 1), ("coarse_pixels", coarse_pixels, 1)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < least:
                raise ValueError(f"{name} must be an integer of at least {least}, not {value!r}")
        self.height, self.width, self.band_rows = int(height), int(width), int(band_rows)
        self.overlap = min(int(overlap), self.band_rows // 2)        # blend zones of two seams never meet
        self.count = -(-self.height // self.band_rows)
        self.window_rows = min(self.height, self.band_rows + 2 * self.overlap)
        block = math.ceil(math.sqrt(self.height * self.width / coarse_pixels))
        block_rows = max(1, min(block, self.overlap // 2))
        coarse_h = -(-self.height // block_rows)
        if coarse_h > coarse_pixels:
            raise ValueError(f"a {self.height}-row field with an overlap of {self.overlap} rows needs more than "
                             f"coarse_pixels = {coarse_pixels} coarse cells; raise band_rows, overlap or coarse_pixels")
        coarse_w = max(1, min(-(-self.width // block), coarse_pixels // coarse_h))
        self.row_edges = np.arange(coarse_h + 1) * self.height // coarse_h
        self.col_edges = np.arange(coarse_w + 1) * self.width // coarse_w
        self.row_centres = (self.row_edges[:-1] + self.row_edges[1:] - 1) / 2.0
        self.col_centres = (self.col_edges[:-1] + self.col_edges[1:] - 1) / 2.0
        self.band_of_block_row = self._assign_block_rows()

    def block_rows_of(self, rows):
        """The block row of each of the pixel rows ``rows`` (an index array)."""
        return np.searchsorted(self.row_edges, rows, side="right") - 1

    def rows(self, k):
        return slice(k * self.band_rows, min(self.height, (k + 1) * self.band_rows))

    def window(self, k):
        start = min(max(0, k * self.band_rows - self.overlap), self.height - self.window_rows)
        return slice(start, start + self.window_rows)

    def weight(self, k, rows):
        """Band k's share (float32) of each row of ``rows``: 1 on its own rows, linear ramps across the seams.

        A ramp spans the ``overlap`` rows centred on a seam, where both windows' solves lie at least
        overlap/2 rows inside their windows (measured: seams 4× smaller than ramps over all 2·overlap rows).
        """
        r = np.arange(rows.start, rows.stop, dtype=np.float64) + 0.5
        w = np.ones(r.shape)
        half = max(1, self.overlap // 2)
        if k > 0:
            w = np.minimum(w, np.clip((r - (k * self.band_rows - half)) / (2 * half), 0.0, 1.0))
        if k < self.count - 1:
            w = np.minimum(w, np.clip(((k + 1) * self.band_rows + half - r) / (2 * half), 0.0, 1.0))
        return w.astype(np.float32)

    def _assign_block_rows(self):
        """For each block row, the band whose window holds it and its neighbours farthest from the window's inner edges."""
        h, coarse_h = self.height, len(self.row_centres)
        i = np.arange(coarse_h)
        top = self.row_edges[np.maximum(i - 1, 0)]
        bottom = self.row_edges[np.minimum(i + 2, coarse_h)]
        own = np.minimum(self.row_centres // self.band_rows, self.count - 1).astype(int)
        best, best_margin = own, np.full(coarse_h, -np.inf)
        for k in (own - 1, own, own + 1):
            k = np.clip(k, 0, self.count - 1)
            start = np.minimum(np.maximum(0, k * self.band_rows - self.overlap), h - self.window_rows)
            stop = start + self.window_rows
            margin = np.minimum(np.where(start > 0, top - start, h), np.where(stop < h, stop - bottom, h))
            better = margin > best_margin
            best, best_margin = np.where(better, k, best), np.where(better, margin, best_margin)
        assert (best_margin >= 0).all(), "a block row's stencil lies in no window"
        return best


def _read_gradients(gradient_rows, rows, width):
    p, q = gradient_rows(rows)
    p = np.asarray(p, np.float32)
    q = np.asarray(q, np.float32)
    shape = (rows.stop - rows.start, width)
    if p.shape != shape or q.shape != shape:
        raise ValueError(f"gradient_rows({rows.start}:{rows.stop}) gave p {p.shape} and q {q.shape}, not {shape}")
    return p, q


def _window_heights(gradient_rows, window, width):
    """Least-squares height in pixels (float32, offset arbitrary) of the rows ``window``, Neumann at
    its edges (:func:`integrate_gradients`, which takes the tilt out of the solve: measured 0.008 →
    0.0003 px RMS on a 192 × 400 window tilted 8°)."""
    return integrate_gradients(*_read_gradients(gradient_rows, window, width))


def _window_block_means(z, window, bands):
    """Block means (float64) of the heights ``z`` of ``window`` on the block rows that lie wholly in it: (first block row, means)."""
    first, last = (int(b) for b in bands.block_rows_of([window.start, window.stop - 1]))
    first += bands.row_edges[first] < window.start
    last -= bands.row_edges[last + 1] > window.stop
    edges = bands.row_edges[first:last + 2]
    sums = np.add.reduceat(np.add.reduceat(z[edges[0] - window.start:edges[-1] - window.start],
                                           bands.col_edges[:-1], axis=1, dtype=np.float64),
                           edges[:-1] - edges[0], axis=0)
    return first, sums / np.outer(np.diff(edges), np.diff(bands.col_edges))


def _coarse_heights(gradient_rows, bands):
    """Height in pixels of the coarse grid's blocks (Hc, Wc) float64: the block means of the least-squares height.

    The least-squares height of a window differs from the whole field's by a discrete harmonic
    function, smooth away from the window's edges, whose Laplacian vanishes: so the coarse Laplacian of
    the window's block means, taken on block rows well inside it, is the coarse Laplacian of the
    field's block means. One sweep over the windows gathers it for every block row, and the coarse
    Poisson problem (Neumann, the anisotropic Laplacian of the blocks' spacing) gives the block means
    back. Exact where the field is integrable; elsewhere the error is that of the harmonic function's
    smoothness at the block scale.

    The base plane is the median of the pixels :func:`integrate_gradients` takes it from
    (:func:`_subsample_median`): each pixel is its block's mean plus its offset from the block mean in
    the window's solve.
    """
    h, w = bands.height, bands.width
    coarse_h, coarse_w = len(bands.row_centres), len(bands.col_centres)
    step_y, step_x = h / coarse_h, w / coarse_w
    # ∫|∇z − g|² dA on cells of step_x × step_y: x-differences weigh step_y/step_x, y-differences step_x/step_y
    weight_x, weight_y = step_y / step_x, step_x / step_y
    div = np.zeros((coarse_h, coarse_w))
    sample_rows = np.arange(0, h, max(1, h // 512))
    sample_cols = np.arange(0, w, max(1, w // 512))
    sample_blocks = np.searchsorted(bands.col_edges, sample_cols, side="right") - 1
    samples = np.empty((len(sample_rows), len(sample_cols)))      # offsets from the block means
    sample_block_rows = bands.block_rows_of(sample_rows)
    for k in range(bands.count):
        nodes = np.flatnonzero(bands.band_of_block_row == k)
        if not nodes.size:
            continue
        window = bands.window(k)
        z = _window_heights(gradient_rows, window, w)
        first, means = _window_block_means(z, window, bands)
        here = means[nodes - first]
        above = means[np.where(nodes > 0, nodes - 1, nodes) - first]      # Neumann: the edge block mirrored
        below = means[np.where(nodes < coarse_h - 1, nodes + 1, nodes) - first]
        left = np.concatenate([here[:, :1], here[:, :-1]], axis=1)
        right = np.concatenate([here[:, 1:], here[:, -1:]], axis=1)
        div[nodes] = weight_x * (left + right - 2.0 * here) + weight_y * (above + below - 2.0 * here)
        mine = bands.band_of_block_row[sample_block_rows] == k
        samples[mine] = (z[sample_rows[mine] - window.start][:, sample_cols]
                         - means[sample_block_rows[mine] - first][:, sample_blocks])
        del z, means, here, above, below, left, right
    z = _solve_poisson(div, weight_x, weight_y)
    samples += z[sample_block_rows][:, sample_blocks]
    z -= np.median(samples)
    return z


def _upsample(z, row_centres, col_centres, rows, cols):
    """Bilinear interpolation of the block values ``z`` at the pixel ``rows`` × ``cols`` (constant beyond the end centres)."""
    c0, c1, t = _interpolation(col_centres, cols)
    t = t.astype(z.dtype)
    along = z[:, c0] * (1 - t) + z[:, c1] * t
    r0, r1, t = _interpolation(row_centres, rows)
    t = t.astype(z.dtype)[:, None]
    return along[r0] * (1 - t) + along[r1] * t


def _interpolation(centres, positions):
    """Indices and weights of linear interpolation between ``centres`` at ``positions`` (constant beyond the ends)."""
    i = np.clip(np.searchsorted(centres, positions, side="right") - 1, 0, max(len(centres) - 2, 0))
    if len(centres) < 2:
        return i, i, np.zeros(len(positions))
    t = np.clip((positions - centres[i]) / (centres[i + 1] - centres[i]), 0.0, 1.0)
    return i, i + 1, t


def _band_heights(gradient_rows, bands, coarse, k):
    """Height in pixels (float32) of band k's window: its own Neumann solve with the coarse grid's low frequencies.

    The correction is the coarse height minus the block means of the window's solve, on the block rows
    that lie wholly in the window, interpolated bilinearly between block centres.
    """
    window = bands.window(k)
    z = _window_heights(gradient_rows, window, bands.width)
    first, means = _window_block_means(z, window, bands)
    correction = coarse[first:first + len(means)] - means
    offset = float(correction.mean())       # the window's own offset: the rest is small, fit for float32
    correction = (correction - offset).astype(np.float32)
    z += np.float32(offset)
    centres = bands.row_centres[first:first + len(means)]
    z += _upsample(correction, centres, bands.col_centres, np.arange(window.start, window.stop, dtype=np.float64),
                   np.arange(bands.width, dtype=np.float64))
    return z


def _blended_bands(gradient_rows, bands, coarse_heights):
    """(rows, z px float32) of each band in order, blended with its neighbours' solves across the seams.

    ``coarse_heights()`` gives the coarse grid (:func:`_coarse_heights`) when the first band is asked for.
    """
    coarse = coarse_heights()
    solved = {}                      # band → (rows held, z) of the bands the next band to yield needs
    for k in range(bands.count + 1):
        if k < bands.count:
            solved[k] = (bands.window(k), _band_heights(gradient_rows, bands, coarse, k))
        j = k - 1                    # band j can be yielded once band j + 1 is solved
        if j < 0:
            continue
        rows = bands.rows(j)
        out = np.zeros((rows.stop - rows.start, bands.width), np.float32)
        for i in (j - 1, j, j + 1):
            if i not in solved:
                continue
            held, z = solved[i]      # band i's share is 0 outside its window
            both = slice(max(rows.start, held.start), min(rows.stop, held.stop))
            if both.start < both.stop:
                out[both.start - rows.start:both.stop - rows.start] += (
                    bands.weight(i, both)[:, None] * z[both.start - held.start:both.stop - held.start])
        solved.pop(j - 1, None)
        held, z = solved[j]          # band j + 1 still needs the rows of band j below its own
        solved[j] = (slice(rows.stop, held.stop), z[rows.stop - held.start:].copy())
        yield rows, out


def integrate_gradient_bands(gradient_rows, height, width, band_rows, overlap=BAND_OVERLAP_ROWS,
                             coarse_pixels=COARSE_PIXELS):
    """Height in pixel units of an (height, width) gradient field, as an iterator of (rows, z) bands: z (h, width) float32.

    The banded counterpart of :func:`integrate_gradients` (same conventions and base plane), for
    fields too large to hold. ``gradient_rows(rows: slice)`` returns p, q (h, width) of those rows; it
    is asked for at most ``band_rows + 2·overlap`` rows at a time (overlap is capped at
    band_rows // 2), each row about 2 + 4·overlap/band_rows times in all. The slices cover rows
    0 … height in order, each of ``band_rows`` rows but the last; a field of at most ``band_rows`` rows
    is :func:`integrate_gradients`'s exactly.

    Two sweeps over windows of band_rows + 2·overlap rows, each solved alone (Neumann boundaries).
    The first gathers the coarse Laplacian of the windows' block means on a grid of at most
    ``coarse_pixels`` blocks (⌈√(height·width/coarse_pixels)⌉ px, at most overlap/2 rows tall) and
    solves the coarse Poisson problem: the block means of the whole field's least-squares height. The
    second replaces each window's block means by those (bilinear between block centres) and blends
    consecutive bands linearly over the ``overlap`` rows centred on their seam. Memory, whatever the
    height: about 50 bytes per pixel of a window ((band_rows + 2·overlap) × width) and 15 per coarse
    cell (measured with tracemalloc, gradient_rows giving new arrays). Raises ValueError on parameters
    it cannot work with at the call; the gradients are read from the first band asked for.
    """
    bands = _Bands(height, width, band_rows, overlap, coarse_pixels)
    if bands.count == 1:
        return _one_band(bands, lambda: integrate_gradients(*_read_gradients(gradient_rows, slice(0, bands.height),
                                                                               bands.width)))
    return _blended_bands(gradient_rows, bands, lambda: _coarse_heights(gradient_rows, bands))


def _one_band(bands, heights):
    """The one band of a field of at most band_rows rows, ``heights()`` computed when it is asked for."""
    yield slice(0, bands.height), heights()


def height_bands(normal_rows, height, width, pixel_pitch_mm, band_rows, overlap=BAND_OVERLAP_ROWS,
                 coarse_pixels=COARSE_PIXELS, min_nz=0.05):
    """Height in millimetres of an (height, width) normal map, as an iterator of (rows, z_mm) bands: z_mm (h, width) float32.

    The banded counterpart of :func:`height_from_normals` (same pitch, ``min_nz`` and float32 range
    check), integrated by :func:`integrate_gradient_bands` (its bands, memory and reads).
    ``normal_rows(rows: slice)`` returns the unit normals (h, width, 3) of those rows, for each row more
    than once. A map of at most ``band_rows`` rows gives :func:`height_from_normals`'s result exactly.
    Raises SessionError when the pitch is not finite and positive (at the call) or the heights in
    millimetres would leave float32's range (before the first band, from the coarse grid, or at the
    band whose peak does).
    """
    pitch = float(pixel_pitch_mm)
    _check_pitch(pitch, 0.0)
    bands = _Bands(height, width, band_rows, overlap, coarse_pixels)

    def read_normals(rows):
        normal = np.asarray(normal_rows(rows))
        if normal.shape != (rows.stop - rows.start, bands.width, 3):
            raise ValueError(f"normal_rows({rows.start}:{rows.stop}) gave {normal.shape}, "
                             f"not {(rows.stop - rows.start, bands.width, 3)}")
        return normal

    if bands.count == 1:
        return _one_band(bands, lambda: height_from_normals(read_normals(slice(0, bands.height)), pitch, min_nz))

    def gradient_rows(rows):
        return gradients_from_normals(read_normals(rows), min_nz)

    def coarse():
        z = _coarse_heights(gradient_rows, bands)
        _check_pitch(pitch, float(np.abs(z).max()))
        return z

    def in_millimetres():
        for rows, z in _blended_bands(gradient_rows, bands, coarse):
            _check_pitch(pitch, float(max(z.max(), -z.min())))
            z *= np.float32(pitch)
            yield rows, z
    return in_millimetres()


def assemble_bands(bands, height, width):
    """The (height, width) float32 array of the (rows, z) bands of :func:`height_bands` or :func:`integrate_gradient_bands`.

    For tests and small sheets: it holds the whole field. Raises ValueError unless the bands cover
    rows 0 … height once, in order.
    """
    out = np.empty((height, width), np.float32)
    start = 0
    for rows, z in bands:
        if rows.start != start or not start < rows.stop <= height or z.shape != (rows.stop - rows.start, width):
            raise ValueError(f"band {rows.start}:{rows.stop} of shape {z.shape} does not follow row {start} "
                             f"of a ({height}, {width}) field")
        out[rows] = z
        start = rows.stop
    if start != height:
        raise ValueError(f"the bands end at row {start} of {height}")
    return out
