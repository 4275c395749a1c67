"""Small least-squares solvers shared by the fits: per-pixel 2 × 2 Levenberg–Marquardt steps and
block-arrow problems (a 2 × 2 block per pixel coupled through a few shared parameters) solved
exactly by the Schur complement.
"""
import numpy as np


def damped_step_2x2(j0, j1, r, lam):
    """Levenberg–Marquardt step (d0, d1) of P independent two-parameter problems, vectorised.

    j0, j1: (P, m) Jacobian columns of the residuals r (P, m); lam: (P,) damping, applied as
    Marquardt's diagonal scaling (1 + λ)·diag(JᵀJ). Solves the damped 2 × 2 normal equations in
    closed form; a singular system gets a determinant of 1e-30 instead of a division by zero.
    """
    a11, a12, a22 = (j0 * j0).sum(1), (j0 * j1).sum(1), (j1 * j1).sum(1)
    b1, b2 = (j0 * r).sum(1), (j1 * r).sum(1)
    d11, d22 = a11 * (1 + lam) + 1e-12, a22 * (1 + lam) + 1e-12
    det = d11 * d22 - a12 * a12
    det = np.where(np.abs(det) > 1e-30, det, 1e-30)
    return -(d22 * b1 - a12 * b2) / det, -(d11 * b2 - a12 * b1) / det


def update_damping(lam, better, moved, tolerance):
    """(λ, done) after a trial step of each problem: λ × 0.3 where the step lowered the cost, × 10
    where it did not; a problem is done once an accepted step moved it less than ``tolerance`` or
    its damping passed 1e6."""
    lam = np.where(better, lam * 0.3, lam * 10.0)
    return lam, (better & (moved < tolerance)) | (lam > 1e6)


def normal_blocks(A, B, r):
    """Gauss–Newton blocks of a block-arrow problem: per-pixel Jacobian A (P, m, 2), shared B (P, m, G),
    residuals r (P, m) → (AᵀA (P, 2, 2), AᵀB (P, 2, G), BᵀB (G, G), Aᵀr (P, 2), Bᵀr (G,))."""
    return (np.einsum("pmi,pmj->pij", A, A), np.einsum("pmi,pmj->pij", A, B), np.einsum("pmi,pmj->ij", B, B),
            np.einsum("pmi,pm->pi", A, r), np.einsum("pmi,pm->i", B, r))


def schur_step(blocks, lam):
    """Levenberg–Marquardt step (du (P, 2), dg (G,)) of :func:`normal_blocks`, damping ``lam``
    (Marquardt's diagonal scaling), solved exactly by the Schur complement on the shared parameters."""
    AtA, AtB, BtB, Atr, Btr = blocks
    damped = AtA + lam * (np.eye(2) * (np.einsum("pii->pi", AtA)[:, :, None] + 1e-12))
    det = damped[:, 0, 0] * damped[:, 1, 1] - damped[:, 0, 1] * damped[:, 1, 0]
    det = np.where(np.abs(det) > 1e-30, det, 1e-30)
    inv = np.stack([np.stack([damped[:, 1, 1], -damped[:, 0, 1]], -1),
                    np.stack([-damped[:, 1, 0], damped[:, 0, 0]], -1)], -2) / det[:, None, None]  # (P, 2, 2)
    BtA_inv = np.einsum("pji,pjk->pik", AtB, inv)        # Bᵀ A (AᵀA + λ)⁻¹
    S = BtB + lam * np.diag(np.diag(BtB) + 1e-12) - np.einsum("pik,pkj->ij", BtA_inv, AtB)
    rhs = Btr - np.einsum("pik,pk->i", BtA_inv, Atr)
    try:
        dg = -np.linalg.solve(S, rhs)
    except np.linalg.LinAlgError:   # a singular complement: the least-norm step
        dg = -np.linalg.pinv(S) @ rhs
    du = -np.einsum("pij,pj->pi", inv, Atr + np.einsum("pij,j->pi", AtB, dg))
    return du, dg


def accepted_step(blocks, lam, cost, trial):
    """Levenberg–Marquardt's inner loop: :func:`schur_step` with the damping raised tenfold until
    ``trial(du, dg) → (parameters, residual, cost)`` lowers ``cost`` (or λ passes 1e8).
    Returns (parameters, residual, cost, λ); the cost is ≥ ``cost`` when no step helped."""
    while True:
        params, r_new, cost_new = trial(*schur_step(blocks, lam))
        if cost_new < cost or lam > 1e8:
            return params, r_new, cost_new, lam
        lam *= 10.0


def block_arrow_levenberg_marquardt(params, residual, blocks_at, trial, max_iterations, tolerance, on_step=None):
    """Levenberg–Marquardt on a block-arrow problem (per-pixel blocks coupled by a few shared parameters).

    ``params``: the current parameters (any object), ``residual`` (P, m) there; ``blocks_at(params,
    residual)`` → :func:`normal_blocks`; ``trial(params, du, dg)`` → (parameters, residual, cost)
    of a step (bounds and projections are the trial's). Each iteration takes the step that
    :func:`accepted_step` finds from damping 1e-3 (then × 0.3 after each accepted step, at least
    1e-9) and stops when no step lowers the cost or the relative decrease falls below
    ``tolerance``. ``on_step(old, new, decrease)`` sees every accepted step.
    Returns (parameters, residual, cost, iterations: the last iteration started).
    """
    cost = float((residual * residual).sum())
    lam, iterations = 1e-3, 0
    for iterations in range(1, max_iterations + 1):
        new, r_new, cost_new, lam = accepted_step(blocks_at(params, residual), lam, cost,
                                                  lambda du, dg, params=params: trial(params, du, dg))
        if cost_new >= cost:
            break
        decrease = (cost - cost_new) / max(cost, 1e-30)
        if on_step is not None:
            on_step(params, new, decrease)
        params, residual, cost = new, r_new, cost_new
        lam = max(lam * 0.3, 1e-9)
        if decrease < tolerance:
            break
    return params, residual, cost, iterations
