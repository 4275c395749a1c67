"""Vectors and angles in the sheet frame of docs/conventions.md.

Sheet frame: x to the right of the image, y up the image (toward row 0), z out of the
sheet toward the sensor; the viewer is +z (orthographic).
"""
import numpy as np

VIEW = np.array([0.0, 0.0, 1.0])


def unit(v, axis=-1):
    """Normalise vectors along ``axis``; zero vectors stay zero."""
    v = np.asarray(v)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def direction_from_angles(elevation_deg, azimuth_deg):
    """Unit vector toward a light at ``elevation_deg`` above the sheet.

    Azimuth is measured in the sheet plane from +x toward +y, in degrees: a linear
    lamp parallel to x on the −y side at elevation e is azimuth −90°, giving
    ``(0, −cos e, sin e)`` as in docs/conventions.md.
    """
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def dot(vectors, v):
    """vectors (..., 3) · v (3,) → (...), float32.

    Written out instead of ``vectors @ v``: numpy hands that to BLAS one row at a time, and
    BLAS's own threads then fight the band threads of :mod:`glossscan_core.parallel`
    (measured: the specular residual of an A4 scan 3× slower on two threads than on one).
    """
    v = np.asarray(v, dtype=np.float32)
    return vectors[..., 0] * v[0] + vectors[..., 1] * v[1] + vectors[..., 2] * v[2]


def half_vector(light):
    """Unit half vector between the light direction(s) ``light`` (..., 3) and the viewer +z."""
    return unit(np.asarray(light, dtype=float) + VIEW)


def normals_from_gradients(p, q):
    """Unit normals from height gradients ``p = ∂z/∂x``, ``q = ∂z/∂y`` (sheet frame).

    n ∝ (−p, −q, 1).
    """
    n = np.stack([-p, -q, np.ones_like(p)], axis=-1)
    return unit(n).astype(np.float32)


def gradients_from_normals(normal, min_nz=0.05):
    """Height gradients (p, q) = (−n_x/n_z, −n_y/n_z), with n_z clamped at ``min_nz``."""
    nz = np.maximum(normal[..., 2], min_nz)
    return -normal[..., 0] / nz, -normal[..., 1] / nz


def angular_error_deg(a, b):
    """Angle in degrees between vector fields ``a`` and ``b`` (..., 3), accurate near 0° (atan2 form)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(cross, np.sum(a * b, axis=-1)))
