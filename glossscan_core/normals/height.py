"""Height from a normal map by least-squares integration (a DCT Poisson solver).

The gradient field of the normals, p = ∂z/∂x = −n_x/n_z and q = ∂z/∂y = −n_y/n_z (sheet frame
of docs/conventions.md, y up the image), is integrated by solving the Poisson equation ∇²z = ∂p/∂x +
∂q/∂y with Neumann boundaries by the discrete cosine transform (Simchony, Chellappa & Shao,
IEEE PAMI 12(5), 1990), which, unlike Frankot–Chellappa's FFT, does not assume the sheet is
periodic.
"""
import numpy as np
from scipy import fft

from ..errors import SessionError
from ..geometry import gradients_from_normals


def integrate_gradients(p, q):
    """Height in pixel units from gradients p = ∂z/∂x, q = ∂z/∂y (H, W).

    Rows run down the image, so the row-wise derivative is −q. The result has median 0
    (the sheet's base plane), float32.
    """
    p = np.asarray(p, np.float32)
    q = np.asarray(q, np.float32)
    h, w = p.shape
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
    d = fft.dctn(div, type=2, norm="ortho", workers=-1, overwrite_x=True)
    del div
    ky = 2.0 * np.cos(np.pi * np.arange(h, dtype=np.float32) / h) - 2.0
    kx = 2.0 * np.cos(np.pi * np.arange(w, dtype=np.float32) / w) - 2.0
    with np.errstate(divide="ignore", invalid="ignore"):   # the mean (0, 0) has a zero divisor
        for a in range(0, h, 256):   # d / (ky + kx) in bands: no full-size denominator
            d[a:a + 256] /= ky[a:a + 256, None] + kx[None, :]
    d[0, 0] = 0.0
    z = fft.idctn(d, type=2, norm="ortho", workers=-1, overwrite_x=True).astype(np.float32, copy=False)
    z -= np.float32(np.median(z[:: max(1, h // 512), :: max(1, w // 512)]))
    return z


def height_from_normals(normal, pixel_pitch_mm, min_nz=0.05):
    """Height map in millimetres, float32, from unit normals (H, W, 3) and the pixel pitch (25.4/dpi mm).

    Integrated in pixel units, then scaled by the pitch; raises SessionError when the pitch is not
    finite and positive or the heights in millimetres would leave float32's range (an absurd dpi).
    """
    pitch = float(pixel_pitch_mm)
    p, q = gradients_from_normals(normal, min_nz)
    z = integrate_gradients(p, q)
    peak = float(max(z.max(), -z.min())) if z.size else 0.0
    f32 = np.finfo(np.float32)
    if not (np.isfinite(pitch) and f32.tiny <= pitch <= f32.max / max(peak, 1.0)):
        raise SessionError(f"a pixel pitch of {pitch:g} mm ({25.4 / pitch if pitch else float('inf'):g} dpi) gives "
                           "heights outside a float32 map's range; give the scan's true dpi in session.json")
    z *= np.float32(pitch)
    return z
