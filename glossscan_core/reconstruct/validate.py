"""Checks between the stages of reconstruct, so that a session that cannot give a result is an
error instead of an empty or meaningless map set.

* :func:`check_passes`, before anything is computed: every pass the stages use must hold some
  usable, lit pixel (not every pixel clipped, black, or non-finite).
* :func:`usable_values`: pass readers whose clip flags also mark values no stage can compute
  with (non-finite, or beyond ±:data:`MAX_PIXEL_VALUE`), so every stage skips them as clipped.
* :func:`check_solved`, right after the normals stage and before the gloss fits: at least
  :data:`MIN_SOLVED_FRACTION` of the pixels solved (an error below), with warnings below
  :data:`WARN_SOLVED_FRACTION` and for an albedo no surface can have.
"""
import numpy as np

from ..errors import UnsolvableSessionError

#: calibrated values (pixel units, ρ·n·s ≈ 0–1 for a calibrated pass) beyond ± this are unusable:
#: their squares and sums over a page would overflow float32 (3.4e38) in the fits
MAX_PIXEL_VALUE = 1e12
#: below this share of solved pixels the normals stage's result is refused (UnsolvableSessionError)
MIN_SOLVED_FRACTION = 0.01
#: below this share of solved pixels the map set is written with a warning (report.json "warnings")
WARN_SOLVED_FRACTION = 0.5
#: a median albedo above this is reported as a warning: no surface reflects more than it receives,
#: so a light.intensity or white_reflectance in session.json is wrong
MAX_PLAUSIBLE_ALBEDO = 1.5
#: two-lamp photometric stereo warns where more than this share of the pixels it judged is brighter than
#: the albedo of its region allows (its albedo varies within a region: there n_x is taken as 0)
ALBEDO_VARIES_WARNING = 0.05
#: pixels looked at per pass by :func:`check_passes` (evenly spaced rows) and per map by the albedo check
CHECK_PIXELS = 1 << 20


def _unusable(values):
    """(…) bool: pixels of ``values`` (…, C) with a channel non-finite or beyond ±MAX_PIXEL_VALUE."""
    return ~(np.abs(values) <= MAX_PIXEL_VALUE).all(axis=-1)


class UsableValues:
    """A pass reader (``read(rows)`` → values, clipped) whose clipped flags also mark pixels with a
    non-finite value or one beyond ±MAX_PIXEL_VALUE in any channel; their values read 0."""

    def __init__(self, reader):
        self.reader = reader

    def read(self, rows=slice(None)):
        values, clipped = self.reader.read(rows)
        if values.size == 0 or (values.min() >= -MAX_PIXEL_VALUE and values.max() <= MAX_PIXEL_VALUE):
            return values, clipped          # the usual case: one min and max, no copy (NaN fails both)
        bad = _unusable(values)
        return np.where(bad[..., None], np.float32(0.0), values), clipped | bad


def usable_values(readers):
    """{pass index: :class:`UsableValues`} of ``readers``."""
    return {index: UsableValues(reader) for index, reader in readers.items()}


def _grid_step(session):
    return max(1, int(np.ceil(np.sqrt(session.height * session.width / CHECK_PIXELS))))


def _row_step(session):
    """Every how many rows :func:`check_passes` reads one (whole rows: a strided read of columns
    would cost as much as the whole row)."""
    return max(1, int(np.ceil(session.height * session.width / CHECK_PIXELS)))


def _name(session, p):
    try:
        return p.file.relative_to(session.root).as_posix()
    except ValueError:
        return p.file.name


def _pass_problem(session, p, reader):
    """Why pass ``p`` can give no pixel (a phrase), or None when some pixel is usable and lit."""
    values, clipped = reader.read(slice(None, None, _row_step(session)))
    unusable = _unusable(values)
    if (~clipped & ~unusable & (values.max(axis=-1) > 0)).any():
        return None
    if unusable.any():
        return (f"no lit pixel whose values are finite and within ±{MAX_PIXEL_VALUE:g} after calibration "
                f"(light.intensity {p.light.intensity:g}; check it and the file's values)")
    if clipped.any():
        where = "the pass or its white reference" if p.white is not None else "the pass"
        level = "the top code" if p.saturation is None else f"saturation {p.saturation:g}"
        return (f"every pixel {'is' if clipped.all() else 'is black or'} clipped ({where} at {level}"
                + (", or the white reference not above the dark frame" if p.white is not None else "")
                + "; lower the exposure, or fix the saturation level or white reference in session.json)")
    return "black, no pixel above 0 (the lamp was off, the exposure too short, or the dark frame is the pass)"


def check_passes(session, readers):
    """Raise UnsolvableSessionError when a pass the stages use (every diffuse pass and the first
    reflector pass) holds no usable, lit pixel; ``readers`` as :func:`glossscan_core.session.open_pass`
    gives them. Looks at about CHECK_PIXELS pixels per pass, in evenly spaced rows."""
    problems = {}
    for p in (*session.diffuse_passes, *session.specular_passes[:1]):
        problem = _pass_problem(session, p, readers[p.index])
        if problem:
            problems.setdefault(problem, []).append(_name(session, p))
    if not problems:
        return
    used = len(session.diffuse_passes) + min(1, len(session.specular_passes))
    what = "; ".join(("every pass" if len(files) == used > 1 else ", ".join(files)) + f": {problem}"
                     for problem, files in problems.items())
    raise UnsolvableSessionError(f"the passes cannot give a map set — {what}; scan those passes again "
                                 "or remove them from session.json")


#: what each method needs at a pixel, for the message of :func:`check_solved`
_NEEDS = {"psn": "photometric stereo needs three lit, unclipped passes of non-coplanar lights at a pixel",
          "ps2": "two-lamp photometric stereo needs both lamp passes lit and unclipped at a pixel",
          "sfs": "shape from shading needs the lamp pass unclipped at a pixel"}


def check_solved(session, method, maps, clipped_counts):
    """Warnings (sentences) about the normals stage's ``maps`` (NormalMaps by ``method``); raises
    UnsolvableSessionError when less than MIN_SOLVED_FRACTION of the pixels were solved.

    Warned: a solved share below WARN_SOLVED_FRACTION, a median albedo above MAX_PLAUSIBLE_ALBEDO.
    ``clipped_counts``: clipped pixels per pass file, as the stage counted them.
    """
    total = maps.unsolved.size
    solved = total - int(np.count_nonzero(maps.unsolved))
    share = solved / total
    clipped = sorted(((n, name) for name, n in clipped_counts.items() if n), reverse=True)[:3]
    why = _NEEDS.get(method, "the method needs usable samples at a pixel")
    if clipped:
        why += " (clipped: " + ", ".join(f"{name} {100 * n / total:.3g} %" for n, name in clipped) + ")"
    if share < MIN_SOLVED_FRACTION:
        raise UnsolvableSessionError(
            f"only {solved} of {total} pixels ({100 * share:.3g} %) could be solved, and a map set needs "
            f"{100 * MIN_SOLVED_FRACTION:g} %: {why}; check the exposure, the saturation levels and the "
            "lights in session.json, and scan again")
    warnings = []
    if share < WARN_SOLVED_FRACTION:
        warnings.append(f"only {100 * share:.3g} % of the pixels could be solved ({why}); the others are "
                        "counted in unsolved_pixels")
    step = _grid_step(session)
    grid = maps.albedo[::step, ::step][~maps.unsolved[::step, ::step]]
    albedo = float(np.median(grid.mean(axis=-1))) if grid.size else 0.0
    if albedo > MAX_PLAUSIBLE_ALBEDO:
        warnings.append(f"the median albedo is {albedo:.3g}, above 1, which no surface reflects: light.intensity "
                        "or white_reflectance in session.json is likely wrong (the albedo and k maps are off by "
                        "the same factor)")
    varies = (maps.method_report or {}).get("inconsistent_fraction", 0.0) if method == "ps2" else 0.0
    if varies > ALBEDO_VARIES_WARNING:
        warnings.append(f"{100 * varies:.1f} % of the pixels are brighter than the albedo of their region allows: the "
                        "albedo varies within a region, which two lamps in one plane cannot tell from the normal's "
                        "tilt across their plane; there that tilt is taken as 0 and follows from integrability, so "
                        "those normals are less certain (scan the sheet turned by 90° as well, rotate-and-rescan, or "
                        "with a third light off the lamps' plane, method psn)")
    return warnings
