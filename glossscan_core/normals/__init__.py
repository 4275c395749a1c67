"""Normal estimators and the method registry.

One estimator per scanner geometry (paper §2, Figure 1): ``psn`` photometric stereo with three or
more non-coplanar lights (§4.2, :mod:`.photometric_stereo`), ``ps2`` two-lamp photometric stereo
(§4.1, symmetric lamps or not, :mod:`.two_lamp`, signs in :mod:`.signs`, lamp lobes in
:mod:`.lamp_lobes`) and ``sfs`` shape from shading (§3.2, :mod:`.sfs`). :func:`choose_method` says
which one a session's passes allow, and why; :func:`plan_reconstruction` decides everything
``reconstruct`` and ``glossscan info`` must agree on; :mod:`.height` integrates the normals to a
height map.
"""
from dataclasses import dataclass

import numpy as np

from ..errors import GlossScanError, TooFewPassesError
from .photometric_stereo import COPLANAR_TOLERANCE, light_conditioning

METHODS = ("auto", "psn", "ps2", "sfs")


def choose_method(session, method="auto"):
    """(method, reason): the normal estimator the session's passes allow, and why.

    ``auto`` picks ``psn`` (photometric stereo, §4.2) with three or more lamp (diffuse) passes
    whose lights are not coplanar, else ``ps2`` (two-lamp photometric stereo, §4.1) with two or
    more coplanar lamps, else ``sfs`` (shape from shading, §3.2) with one. An explicit method
    that the passes cannot support raises TooFewPassesError naming what is missing.
    """
    if method not in METHODS:
        raise GlossScanError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    lights = np.array([p.light.direction for p in session.diffuse_passes]) if session.diffuse_passes else np.zeros((0, 3))
    n = len(lights)
    cond = light_conditioning(lights) if n >= 3 else 0.0
    spread = float(np.linalg.svd(lights, compute_uv=False)[1] / np.linalg.svd(lights, compute_uv=False)[0]) if n >= 2 else 0.0
    reflector = " and the reflector pass's specular peak" if session.specular_passes else ""
    if n >= 3 and cond >= COPLANAR_TOLERANCE:
        if method in ("auto", "psn"):
            kind = "robust" if n >= 4 else "least squares"
            return "psn", f"{n} diffuse passes with non-coplanar lights (conditioning {cond:.3f}): photometric stereo, {kind}"
    elif method == "psn":
        why = (f"the {n} diffuse lights are coplanar (conditioning {cond:.4f}), so one normal component is invisible"
               if n >= 3 else f"the session has {n} diffuse pass{'es' if n != 1 else ''}, photometric stereo needs 3")
        raise TooFewPassesError(f"method psn: {why}; add a lamp pass off the lamps' plane (a point light, or the "
                                "sheet rotated by 90°), or use --method ps2 / sfs / auto")
    if method in ("auto", "ps2") and n >= 2:
        if spread < 0.1:
            if method == "ps2":
                raise TooFewPassesError(f"method ps2: the {n} lamp directions are (nearly) parallel; add a lamp "
                                        "pass from the other side of the scan axis (e.g. −45°)")
        elif n >= 3 and cond >= COPLANAR_TOLERANCE:
            return "ps2", (f"two-lamp photometric stereo requested: the first two of {n} diffuse passes, albedo by "
                           "histogram peak per region, sign of n_x by integrability")
        else:
            return "ps2", (f"{n} diffuse passes with coplanar lights: two-lamp photometric stereo (§4.1) with the "
                           f"histogram-peak albedo per region (fitted with the lamps' lobes where a reflector pass "
                           f"lies in the lamps' plane); the sign of the normal's out-of-plane component is "
                           f"resolved by integrability from the multiple-root pixels{reflector}")
    elif method == "ps2":
        raise TooFewPassesError(f"method ps2: the session has {n} diffuse pass{'es' if n != 1 else ''}, two-lamp "
                                "photometric stereo needs 2 (the scanner lamp at 45° and a second at −45°)")
    if n >= 1:
        extra = f" ({n - 1} more diffuse passes unused)" if n > 1 else ""
        return "sfs", (f"shape from shading (Zheng–Chellappa, §3.2) on the first diffuse pass{extra}, histogram-peak "
                       f"albedo per region{reflector}" + (" pinning the half vector" if reflector else ""))
    raise TooFewPassesError("the session has no diffuse (lamp) pass: every method needs at least one; add a "
                            "pass under the scanner lamp")


@dataclass(frozen=True)
class Plan:
    """What a session gives before any pixel is read (:func:`plan_reconstruction`).

    scan: the session as loaded (lights in the scanner frame, turned passes as scanned);
    session: what the estimators see (every light in the sheet frame, rotations 0);
    method, reason: :func:`choose_method` on ``session``; registration: the
    :class:`~glossscan_core.registration.RegistrationPlan` of ``scan``.
    """

    scan: object
    session: object
    method: str
    reason: str
    registration: object


def plan_reconstruction(scan, method="auto"):
    """The :class:`Plan` of a loaded session ``scan`` (a :class:`~glossscan_core.session.Session`):
    the normal estimator (on the lights in the sheet frame, so that a rotate-and-rescan session's
    turns count) and what registration does with each pass. ``reconstruct`` runs it and
    ``glossscan info`` prints it, so the two agree.

    Raises TooFewPassesError (the passes allow no method, or not the one asked for) or
    RegistrationError (a stored registration to another pass than the reference).
    """
    from ..registration import plan_registration, sheet_frame_session   # registration imports this package
    session = sheet_frame_session(scan)
    chosen, reason = choose_method(session, method)
    return Plan(scan, session, chosen, reason, plan_registration(scan))
