"""The lamps' own specular lobes, removed from coplanar lamp passes before two-lamp PS.

The 45° lamp passes of a glossy sheet carry the lobe k·exp(−α²/2σ²)/cos θ (paper §3.3, eq. 1).
With every light in the lamps' plane, σ, k, the albedo per region and the in-plane normals are
fitted jointly under the full model (:func:`glossscan_core.gloss.refine.fit_in_plane_model`), and
the predicted lobes are subtracted from the lamp passes.
"""
from dataclasses import dataclass, field

import numpy as np

from ..errors import TwoLampError
from ..geometry import half_vector, unit
from ..gloss.fit import fit_reflector_lobe
from ..gloss.refine import fit_in_plane_model, refine_in_plane
from ..reflectance import lobe, lobe_from_cos, lobe_gradient
from .photometric_stereo import grey
from .two_lamp import lamp_plane

#: most Levenberg–Marquardt iterations of the joint σ, k, albedo, in-plane normal fit per region
JOINT_ITERATIONS = 100
#: the joint fit keeps its own albedo scale only where k ≥ this fraction of ρ: a fainter lobe leaves ρ
#: and |u| nearly inseparable, and a lobe shape off the model moves ρ (measured, Cycles print at
#: 128 px: matte paper, k 0.05 ≈ 6 % of ρ, fitted 2.7 % above its histogram peak, 7.5° mean error)
JOINT_ALBEDO_MIN_LOBE = 0.1
#: the lamps' lobes must lower the joint fit's cost by this fraction against the paper's model (§4.1:
#: lamp passes diffuse, ρ their histogram peak, a lobe in the reflector only), or that model is taken.
#: Measured on the Cycles suite (256 px): emboss (tilt 0.7°) 4.2 %, the matte paper of the print
#: −1.0 % (the joint fit walked to σ 0.38, k 0.47 on emboss, a lamp lobe as large as its diffuse
#: part: ρ half, ΔE 13.7); bumps 92 %, gold 94 %, the print's glossy ink 33 %, crumple 21 %. A flat
#: 128 px forward-model sheet with a ±3 % albedo mottle reached 14.6 % (ρ 0.36 for 0.72), hence also:
LAMP_LOBE_MIN_GAIN = 0.1
#: … the RMS in-plane tilt of the region's sample must reach this, or the lamps' lobe is not told from ρ
#: (measured: emboss 1.12°, that flat sheet 0.11°; gold 3.52°, print ink 5.10°, crumple 7.80°, bumps 12.3°)
LAMP_LOBE_MIN_TILT_DEG = 2.0


@dataclass
class LobeRemoval:
    """Result of :func:`remove_lamp_lobes`."""

    images: np.ndarray      # (N, H, W, C) the lamp passes less their predicted lobes
    albedo: np.ndarray      # (R, C) albedo per region, fitted with σ, k from the §3.1 histogram peak of |g_in|
    sigma: np.ndarray       # (R,) σ per region from the lamp and reflector passes, radians
    k: np.ndarray           # (R,) k per region, pixel units
    report: dict = field(default_factory=dict)


def _lobe_in_plane(u, h_in, z_in, sigma, k):
    """Lobe of eq. (1) and its gradient in u, for cos α = u·h', cos θ = u·z' (in-plane)."""
    value, d_cos_alpha, d_cos_theta = lobe_gradient(u @ h_in, u @ z_in, sigma, k)
    return value, d_cos_alpha[..., None] * h_in + d_cos_theta[..., None] * z_in


def _lobe_fraction_se(albedo_of, alpha_z, s_z, g, covariance, step=1e-6):
    """(f, standard error of f): f = the lamps' mean lobe at n = +z over their mean diffuse value there.

    g = (log σ, k, extra…) as in :func:`glossscan_core.gloss.refine.fit_in_plane_model`, ``covariance`` its (G, G)
    covariance there; albedo_of(g) → (C,). The error is propagated to first order (forward differences).
    """
    def fraction(gg):
        diffuse = float(np.mean(albedo_of(gg))) * float(np.mean(s_z))
        return float(np.mean(lobe(alpha_z, 1.0, np.exp(gg[0]), gg[1])) / max(diffuse, 1e-9))

    f0 = fraction(g)
    grad = np.array([(fraction(g + step * e) - f0) / step for e in np.eye(g.size)])
    return f0, float(np.sqrt(max(float(grad @ covariance @ grad), 0.0)))


def _in_plane_gauss_newton(u, x, ok, rho, l_in, h_in, z_in, sigma, k, steps):
    """In-plane normal parts u (H, W, 2) refined per pixel by ``steps`` Gauss–Newton steps on
    ρ·L_in u + lobe_i(u) = x_i (analytic Jacobians, at most 0.2 per step).

    x (N, H, W) grey lamp passes, ok (N, H, W) their valid samples; rho, sigma, k (H, W); l_in,
    h_in (N, 2) the in-plane lights and half vectors, z_in (2,) the viewer's.
    """
    for _ in range(steps):
        res = rho[None] * np.einsum("nk,hwk->nhw", l_in, u) - x
        jac = rho[None, ..., None] * l_in[:, None, None, :]
        for i in range(len(l_in)):
            value, grad = _lobe_in_plane(u, h_in[i], z_in, sigma, k)
            res[i] += value
            jac[i] += grad
        res *= ok
        jac *= ok[..., None]
        jtj = np.einsum("nhwa,nhwb->hwab", jac, jac) + 1e-9 * np.eye(2)
        jtr = np.einsum("nhwa,nhw->hwa", jac, res)
        step = np.linalg.solve(jtj, -jtr[..., None])[..., 0]
        step_norm = np.linalg.norm(step, axis=-1, keepdims=True)
        u = u + step * np.minimum(1.0, 0.2 / np.maximum(step_norm, 1e-12))   # at most 0.2 per step
    return u


def remove_lamp_lobes(images, lights, specular, specular_light, labels=None, valid=None, rounds=8,
                      newton_steps=8, max_samples=20000, seed=0, specular_valid=None, max_joint_samples=4000):
    """Remove the specular lobes from coplanar lamp passes before two-lamp PS; σ, k, ρ fitted with them.

    The 45° passes of a glossy sheet carry the lobe k·exp(−α_i²/2σ²)/cos θ (paper §3.3, eq. 1);
    it makes |g_in| > ρ and bends the normals toward the lamps. When the reflector's light, every
    half vector h_i and the viewer lie in the lamps' plane, α_i, θ and the reflector's diffuse part
    depend on the in-plane part u of the normal only — not on the sign of n_x — so σ and k can be
    fitted before the sign is known. Per region, P = the histogram peak (§3.1) of the raw |g_in|
    is read at n = +z, where the lamps add their lobes L_i(+z): ρ(σ, k) = P − z'·L_in⁺ L(+z).

    1. Start: ``rounds`` rounds of σ, k per region by least squares of the reflector pass against
       ρ(σ, k)·max(0, u·s_r) + lobe_r(u) (``max_samples`` pixels, drawn with ``seed``), then u per
       pixel by Gauss–Newton on ρ·L_in u + lobe_i(u) = x_i (``newton_steps``, vectorised).
    2. Joint: per region, σ, k, a scale per channel of ρ(σ, k) and the u of up to
       ``max_joint_samples`` pixels by one Levenberg–Marquardt over every pass (lamps and reflector,
       ``specular_valid`` its unclipped pixels) and channel (:func:`glossscan_core.gloss.refine.fit_in_plane_model`,
       at most JOINT_ITERATIONS). Alternating σ, k with u (step 1 alone) stalled where a broad
       lobe trades with the albedo; and the histogram peak misses ρ where the sheet has little flat
       part (measured: 25 % on the 32 px several-bumps sheet, 6 % in one channel at 8 bit), which
       two-lamp PS turns into n_x errors of tens of degrees. ρ is fitted with u free of |u| ≤ 1:
       the bound biased it high on noisy flat pixels (0.2 %, 3.9° there). A region whose lobe is
       faint (k < JOINT_ALBEDO_MIN_LOBE·ρ) is fitted again with ρ tied to its histogram peak
       (``report["albedo_fitted"]`` False), since a faint lobe cannot pin ρ.
       A free-albedo region is checked against the paper's model (§4.1: lamp passes diffuse, ρ
       their histogram peak, a lobe in the reflector only; ``lobe_weight``), fitted the same way:
       unless the lamps' lobes lower the cost by LAMP_LOBE_MIN_GAIN and the sample's in-plane
       tilt (RMS) reaches LAMP_LOBE_MIN_TILT_DEG, the lamp lobe is not supported by the data and
       that model is taken (``joint[r]["lamp_lobe_supported"]`` False, ``"reason"``; nothing comes
       off the lamp passes). ``joint[r]["lobe_at_up_se"]`` is the formal standard error of the
       lobe fraction at n = +z from the Schur complement; it is reported, not used: it assumes
       noise only and came out small (1.009 ± 0.061) on the Cycles emboss, whose albedo mottle the
       model lacks.
    3. u per pixel over every pass and channel with the region's ρ, σ, k (:func:`glossscan_core.gloss.refine.refine_in_plane`).

    Returns the passes less their lobes (white: every channel), the jointly fitted albedo per
    region (R, C), σ and k. Raises TwoLampError unless the reflector and the viewer lie in the
    lamps' plane.
    """
    from ..albedo import histogram_peak
    images = np.asarray(images, dtype=np.float32)
    n, h, w, ch = images.shape
    lights = np.asarray(lights, dtype=float)
    basis, m = lamp_plane(lights)
    s_r = np.asarray(specular_light, dtype=float)
    if abs(float(s_r @ m)) > 0.02 or abs(float(m[2])) > 0.02:
        raise TwoLampError("the reflector's light and the viewer must lie in the lamps' plane to fit the lobes "
                           "without the sign of the normal's out-of-plane component")
    labels = np.zeros((h, w), np.int64) if labels is None else np.asarray(labels, np.int64)
    regions = int(labels.max()) + 1
    ok = np.ones((n, h, w), bool) if valid is None else np.asarray(valid, bool)
    usable = ok.all(axis=0)
    x = grey(images).astype(np.float64)
    x_r = grey(np.asarray(specular, np.float32)).astype(np.float64)
    l_in = lights @ basis                                          # (N, 2)
    pinv = np.linalg.pinv(l_in)
    h_in = [half_vector(s) @ basis for s in lights]
    hr_in, z_in, sr_in = half_vector(s_r) @ basis, np.array([0.0, 0.0, 1.0]) @ basis, s_r @ basis
    alpha_z = np.array([np.arccos(np.clip(float(half_vector(s)[2]), -1, 1)) for s in lights])
    lift = z_in @ pinv                                             # ρ bias per unit lobe at n = +z
    g_raw = np.einsum("kn,nhw->hwk", pinv, x)
    pseudo = np.linalg.norm(g_raw, axis=-1)
    peak = np.array([histogram_peak(pseudo[(labels == r) & usable]) if np.any((labels == r) & usable)
                     else np.nanmedian(pseudo[usable]) for r in range(regions)])

    def rho_of(r, sigma, k):
        return peak[r] - float(lift @ lobe(alpha_z, 1.0, sigma, k))

    sigma = np.full(regions, 0.2)
    k = np.zeros(regions)
    fitted = np.zeros(regions, bool)
    rho_r = peak.copy()
    u = g_raw / peak[labels][..., None]
    rng = np.random.default_rng(seed)
    history = []
    for _ in range(rounds):
        u = np.where(np.linalg.norm(u, axis=-1, keepdims=True) > 1.0, unit(u), u)
        for r in range(regions):
            idx = np.flatnonzero(((labels == r) & usable).ravel())
            if idx.size < 20:
                continue
            if idx.size > max_samples:
                idx = rng.choice(idx, max_samples, replace=False)
            ur = u.reshape(-1, 2)[idx]
            fit_s, fit_k = fit_reflector_lobe(x_r.ravel()[idx], np.maximum(ur @ sr_in, 0.0),
                                              np.arccos(np.clip(ur @ hr_in, -1.0, 1.0)), ur @ z_in,
                                              lambda sg, kk, r=r: rho_of(r, sg, kk), (sigma[r], k[r]))
            if fitted[r]:     # damped: the plain fixed point σ, k ↔ u oscillates with period 2
                sigma[r], k[r] = np.sqrt(sigma[r] * fit_s), np.sqrt(k[r] * fit_k)
            else:
                sigma[r], k[r] = fit_s, fit_k
            fitted[r] = True
            rho_r[r] = rho_of(r, sigma[r], k[r])
        rho = rho_r[labels]
        sig_map, k_map = sigma[labels], k[labels]
        u_before = u
        u = _in_plane_gauss_newton(u, x, ok, rho, l_in, h_in, z_in, sig_map, k_map, newton_steps)
        if len(history):
            u = 0.5 * (u + u_before)
        history.append({"sigma": sigma.round(5).tolist(), "k": k.round(5).tolist(), "albedo_grey": rho_r.round(5).tolist()})
    peak_c = np.full((regions, ch), np.nan)                        # §3.1 peak of |g_in| per channel
    for c in range(ch):
        pc = np.linalg.norm(np.einsum("kn,nhw->hwk", pinv, images[..., c].astype(np.float64)), axis=-1)
        for r in range(regions):
            sel = (labels == r) & usable
            if sel.any():
                peak_c[r, c] = histogram_peak(pc[sel])

    def albedo_of(r, sg, kk, *log_scale):
        return np.exp(np.asarray(log_scale or 0.0)) * (peak_c[r] - float(lift @ lobe(alpha_z, 1.0, sg, kk)))

    # joint stage: σ, k per region together with its sample's u, over every pass (lamps and
    # reflector) and channel (gloss.refine.fit_in_plane_model), then u per pixel (gloss.refine.refine_in_plane)
    all_x = np.concatenate([images, np.asarray(specular, np.float32)[None]], axis=0).reshape(n + 1, h * w, ch)
    spec_ok = np.ones((h, w), bool) if specular_valid is None else np.asarray(specular_valid, bool)
    all_ok = np.concatenate([ok, spec_ok[None]], axis=0).reshape(n + 1, h * w)
    all_l, all_h = np.vstack([l_in, sr_in]), np.vstack([*h_in, hr_in])
    u_flat = u.reshape(-1, 2).astype(np.float64)
    joint = []
    scale = np.zeros((regions, ch))
    fitted_albedo = np.zeros(regions, bool)
    lamp_weight = np.ones(regions)                                 # 0: the paper's model, lamp passes diffuse
    for r in range(regions):
        idx = np.flatnonzero(((labels == r) & usable).ravel())
        if idx.size < 20 or not fitted[r]:
            joint.append(None)
            continue
        if idx.size > max_joint_samples:
            idx = np.sort(rng.choice(idx, max_joint_samples, replace=False))
        samples = (all_x[:, idx], all_l, all_h, z_in, all_ok[:, idx], u_flat[idx])
        s_j, k_j, u_j, rep = fit_in_plane_model(*samples, lambda sg, kk, *f, r=r: albedo_of(r, sg, kk, *f), sigma[r], k[r],
                                                (0.0,) * ch, max_iterations=JOINT_ITERATIONS)
        fitted_albedo[r] = k_j >= JOINT_ALBEDO_MIN_LOBE * float(np.mean(albedo_of(r, s_j, k_j, *rep["extra"])))
        if not fitted_albedo[r]:      # a faint lobe cannot pin ρ: tied to the histogram peak instead
            s_j, k_j, u_j, rep = fit_in_plane_model(*samples, lambda sg, kk, r=r: albedo_of(r, sg, kk), sigma[r], k[r],
                                                    max_iterations=JOINT_ITERATIONS)
            rep["extra"] = [0.0] * ch
        cov = np.asarray(rep.pop("covariance"))
        rep["lobe_at_up"], rep["lobe_at_up_se"] = _lobe_fraction_se(
            lambda gg, r=r: albedo_of(r, float(np.exp(gg[0])), gg[1], *gg[2:]), alpha_z, lights[:, 2],
            np.array([np.log(s_j), k_j, *rep["extra"]][:len(cov)]), cov)
        rep["lamp_lobe_supported"] = None        # a faint lobe, tied to the histogram peak above
        if fitted_albedo[r]:
            # the paper's model (§4.1): lamp passes diffuse, ρ their histogram peak, a lobe in the reflector
            # only; the free-albedo fit must beat it by LAMP_LOBE_MIN_GAIN (a faint lobe is tied above)
            s_p, k_p, u_p, rep_p = fit_in_plane_model(*samples, lambda sg, kk, r=r: peak_c[r], s_j, k_j,
                                                      max_iterations=JOINT_ITERATIONS, lobe_weight=[0.0] * n + [1.0])
            rep["paper_model"] = {"sigma": round(s_p, 5), "k": round(k_p, 5), "cost_end": rep_p["cost_end"]}
            gain = 1.0 - rep["cost_end"] / max(rep_p["cost_end"], 1e-30)
            tilt = float(np.degrees(np.sqrt(np.mean(np.arctan2(u_j @ np.array([-z_in[1], z_in[0]]), u_j @ z_in) ** 2))))
            rep["lamp_lobe_gain"], rep["in_plane_tilt_rms_deg"] = round(float(gain), 5), round(tilt, 3)
            if gain < LAMP_LOBE_MIN_GAIN or tilt < LAMP_LOBE_MIN_TILT_DEG:   # the lamps' lobe is not supported
                rep["lamp_lobe_supported"] = False
                rep["reason"] = (f"the lamps' lobes lower the cost by {100 * gain:.1f} % against the paper's model "
                                 f"(lamp passes diffuse, ρ their histogram peak; {100 * LAMP_LOBE_MIN_GAIN:g} % needed) "
                                 f"on an in-plane tilt of {tilt:.2f}° RMS ({LAMP_LOBE_MIN_TILT_DEG:g}° needed): the "
                                 "lobe in the lamp passes cannot be told from ρ here, so the paper's solution is taken")
                rep["free_fit"] = {"sigma": round(s_j, 5), "k": round(k_j, 5), "extra": rep["extra"]}
                s_j, k_j, u_j = s_p, k_p, u_p
                lamp_weight[r] = 0.0
                fitted_albedo[r] = False
                rep["extra"] = [0.0] * ch
            else:
                rep["lamp_lobe_supported"] = True
        sigma[r], k[r], scale[r] = s_j, k_j, rep["extra"]
        u_flat[idx] = u_j
        joint.append({"sigma": round(s_j, 5), "k": round(k_j, 5), "albedo_fitted": bool(fitted_albedo[r]),
                      **{key: (round(v, 9) if isinstance(v, float) else v) for key, v in rep.items()}})
    albedo_c = np.stack([albedo_of(r, sigma[r], k[r], *scale[r]) if lamp_weight[r] else peak_c[r]
                         for r in range(regions)])
    flat_labels = labels.ravel()
    todo = np.flatnonzero(usable.ravel() & (k[flat_labels] > 0))
    for first in range(0, todo.size, 1 << 15):                     # bounded memory on large scans
        at = todo[first:first + (1 << 15)]
        lab = flat_labels[at]
        weight = np.concatenate([np.repeat(lamp_weight[lab][:, None], n, axis=1), np.ones((at.size, 1))], axis=1)
        u_flat[at], _ = refine_in_plane(all_x[:, at], all_l, all_h, z_in, all_ok[:, at], u_flat[at],
                                        albedo_c[lab], sigma[lab], k[lab], lobe_weight=weight)
    u = u_flat.reshape(h, w, 2)
    lobes = np.stack([lobe_from_cos(u @ h_in[i], u @ z_in, sigma[labels], k[labels]) * (u @ l_in[i] > 0)
                      for i in range(n)]) * ok * lamp_weight[labels]
    lobe_z = lamp_weight * lobe(alpha_z[:, None], 1.0, sigma, k)                   # (N, R) at n = +z
    cleaned = np.maximum(images - lobes[..., None].astype(np.float32), 0.0)
    # how much the lobes lift a flat pixel (n = +z), relative to its diffuse value, worst region
    rho_grey = np.maximum(np.nanmean(albedo_c, axis=1), 1e-6)
    lift_up = float(np.max(lobe_z.mean(axis=0) / (rho_grey * np.mean(lights[:, 2]))))
    return LobeRemoval(cleaned.astype(np.float32), albedo_c, sigma.copy(), k.copy(),
                       {"rounds": history, "joint": joint, "albedo_fitted": fitted_albedo.tolist(),
                        "lobe_max": float(lobes.max()), "lobe_at_up": lift_up,
                        "lamp_lobes_removed": (lamp_weight > 0).tolist()})
