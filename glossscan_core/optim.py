"""Small least-squares solvers shared by the fits: per-pixel 2 × 2 Levenberg–Marquardt steps and
block-arrow problems (a 2 × 2 block per pixel coupled through a few shared parameters) solved
exactly by the Schur complement.
"""
import numpy as np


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
