"""Sign of the out-of-plane normal component for two-lamp photometric stereo (paper §4.1).

Two lamps in one plane fix |n_x| but not its sign. The sign is resolved over the sheet by
integrability (the curl of the gradient field), seeded by the multiple-root pixels, then refined
column by column.
"""
import numpy as np
from scipy.linalg import solve_banded
from scipy.ndimage import (
    binary_erosion,
    binary_opening,
    distance_transform_edt,
    gaussian_filter,
    label,
)

from ..geometry import gradients_from_normals, unit


def curl(p, q):
    """∂p/∂y − ∂q/∂x by central differences (y up the image: ∂/∂y = −∂/∂row)."""
    pp = np.pad(p, 1, mode="edge")
    qp = np.pad(q, 1, mode="edge")
    dp_dy = 0.5 * (pp[:-2, 1:-1] - pp[2:, 1:-1])
    dq_dx = 0.5 * (qp[1:-1, 2:] - qp[1:-1, :-2])
    return dp_dy - dq_dx


def _component_energies(labels, count, e_plus, e_minus):
    """Σ curl² per component for the + and − sign, over pixels whose 3×3 stencil stays in it (or on seeds)."""
    pad = np.pad(labels, 1, mode="edge")
    own = np.ones(labels.shape, bool)
    for di in (0, 1, 2):
        for dj in (0, 1, 2):
            nb = pad[di:di + labels.shape[0], dj:dj + labels.shape[1]]
            own &= (nb == labels) | (nb == 0)
    use = own & (labels > 0)
    return (np.bincount(labels[use], e_plus[use], minlength=count + 1),
            np.bincount(labels[use], e_minus[use], minlength=count + 1))


def resolve_signs(n_in, a, m, seeds, solved, opening_px=3, weak=0.3, min_part=20, max_erosion=6, local_px=4.0,
                  prior=None, cut=None):
    """Sign of n·m per pixel: one per connected ambiguous component, by integrability (step 4).

    A component whose evidence is weak (|E₊ − E₋|/(E₊ + E₋) < ``weak``) may be two merged across a
    bridge of noise: it is eroded step by step (up to ``max_erosion`` px) until it falls apart into
    parts of at least ``min_part`` px, and each part is decided on its own; if it stays weak, its
    pixels take the sign of the curl evidence averaged over ``local_px`` around them.

    ``prior`` (H, W): n·m of another solution that saw more of the sheet (a band's: the sheet
    stage's), and ``cut`` (H, W) bool the pixels where this image was cut from that sheet (a band's
    edge rows inside it). A component that touches ``cut`` lacks part of its integrability
    evidence: its evidence is each sign's squared distance from the prior, (±a − prior)², so it
    takes the prior's sign where its |n·m| is large. The others are decided by the curl, as on the
    whole sheet.
    """
    ambiguous = solved & ~seeds                    # a = 0 (w2 < 0 by noise) is neutral, but keeps components whole
    core = binary_opening(ambiguous, structure=np.ones((opening_px, opening_px), bool))
    labels, count = label(core)
    e_plus = curl(*gradients_from_normals(unit(n_in + a[..., None] * m))) ** 2
    e_minus = curl(*gradients_from_normals(unit(n_in - a[..., None] * m))) ** 2
    if prior is not None and cut is not None and count:
        touched = np.bincount(labels[cut], minlength=count + 1) > 0
        touched[0] = False
        at = touched[labels]
        e_plus = np.where(at, (a - prior) ** 2, e_plus)
        e_minus = np.where(at, (a + prior) ** 2, e_minus)
    ep, em = _component_energies(labels, count, e_plus, e_minus)
    conf_of = np.abs(ep - em) / np.maximum(ep + em, 1e-30)
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    splits = 0
    for c in np.flatnonzero((conf_of < weak) & (sizes >= 2 * min_part))[1:] if count else []:
        region = labels == c
        for erosion in range(1, max_erosion + 1):
            parts, n_parts = label(binary_erosion(region, iterations=erosion))
            big = np.flatnonzero(np.bincount(parts.ravel(), minlength=n_parts + 1)[1:] >= min_part) + 1
            if len(big) >= 2:
                keep = np.isin(parts, big)
                _, (ii, jj) = distance_transform_edt(~keep, return_indices=True)
                sub = np.where(region, parts[ii, jj], 0)            # the rest of the component: nearest part
                for b in big:
                    count += 1
                    labels[sub == b] = count
                splits += 1
                break
    if splits:
        ep, em = _component_energies(labels, count, e_plus, e_minus)
    sign_of = np.where(ep <= em, 1.0, -1.0)
    conf_of = np.abs(ep - em) / np.maximum(ep + em, 1e-30)
    sign_of[0], conf_of[0] = 1.0, 0.0
    # pixels outside every component (cut by the opening) take their nearest component's sign
    if count:
        _, (ii, jj) = distance_transform_edt(labels == 0, return_indices=True)
        nearest = labels[ii, jj]
    else:
        nearest = labels
    sign = sign_of[nearest]
    conf = conf_of[nearest]
    # a component still weak (one that holds both signs without a waist to cut, e.g. a bump as
    # wide as the sheet whose n·m = 0 line the noise hides) is decided pixel by pixel: the sign
    # whose curl is smaller, the evidence e₋ − e₊ averaged over ``local_px`` (Gaussian std)
    weak_pixels = np.isin(nearest, np.flatnonzero(conf_of < weak)) & (nearest > 0)
    if weak_pixels.any():
        inside = (labels > 0).astype(float)
        evidence = gaussian_filter((e_minus - e_plus) * inside, local_px)
        total = gaussian_filter((e_minus + e_plus) * inside, local_px)
        local_sign = np.where(evidence >= 0, 1.0, -1.0)
        local_conf = np.abs(evidence) / np.maximum(total, 1e-30)
        use_local = weak_pixels & (local_conf > conf)
        sign = np.where(use_local, local_sign, sign)
        conf = np.where(use_local, local_conf, conf)
    conf = np.where(seeds | (a == 0), 1.0, np.where(labels > 0, conf, 0.5 * conf))
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    n_weak = int(np.sum((conf_of[1:] < 0.1) & (sizes[1:] >= 50)))
    return sign, conf.astype(np.float32), {"components": int(len(np.unique(labels)) - 1), "weak_components": n_weak,
                                           "components_split": splits}


def refine_columns(p, q, var_p, var_step):
    """Per column: argmin Σ (p̂ − p)²/var_p + Σ (p̂[i+1] − p̂[i] − d[i])²/var_step (step 5).

    var_p (H, W); var_step a scalar or (H − 1, W), one per link of rows i, i + 1.
    """
    h, w = p.shape
    qp = np.pad(q, ((0, 0), (1, 1)), mode="edge")
    dq_dx = 0.5 * (qp[:, 2:] - qp[:, :-2])
    d = -0.5 * (dq_dx[1:] + dq_dx[:-1])            # (h−1, w): p[i+1] − p[i] along the rows
    wd = 1.0 / var_p                                # (h, w)
    lam = np.broadcast_to(1.0 / np.asarray(var_step, float), (h - 1, w))
    diag = wd.copy()
    diag[:-1] += lam
    diag[1:] += lam
    rhs = wd * p
    rhs[:-1] -= lam * d
    rhs[1:] += lam * d
    # all columns as one banded system: column-major order, no coupling across columns
    n = h * w
    ab = np.zeros((3, n))
    ab[1] = diag.T.ravel()
    off = np.zeros((w, h))
    off[:, :-1] = -lam.T                            # last row of a column: no link to the next column
    off = off.ravel()
    ab[0, 1:] = off[:-1]
    ab[2, :-1] = off[:-1]
    sol = solve_banded((1, 1), ab, rhs.T.ravel(), check_finite=False)
    return sol.reshape(w, h).T
