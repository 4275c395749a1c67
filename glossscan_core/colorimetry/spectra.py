"""Spectra on one wavelength grid: illuminants, sensors, reflectance sets, observer, band responses.

Every band of a scan (one channel of one pass) has an effective spectral response
``r_b(λ) = lamp(λ)·filter(λ)·sensor_c(λ)``; after white calibration a sheet of spectral
reflectance ρ(λ) reads ``v_b = Σ ρ r_b / Σ r_b`` (a perfect white reads 1). Spectra live on
:data:`SHAPE` (380–730 nm every 10 nm, 36 samples; the range of the ColorChecker data). All data
sets (illuminants, light sources, camera sensitivities, reflectances, colour matching functions)
come from colour-science.
"""
from __future__ import annotations

import csv
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np

with warnings.catch_warnings():   # colour-science warns that matplotlib (plotting only) is absent
    warnings.simplefilter("ignore")
    import colour
    import colour.quality
from ..errors import IlluminantError, SpectralError

__all__ = ['SHAPE', 'FINE_SHAPE', 'WAVELENGTHS_NM', 'OBSERVER', 'illuminant_names', 'illuminant_spd', 'read_spd_csv', 'sensor_sensitivities', 'reflectance_set', 'TRAINING_SETS', 'observer_weights', 'reflectance_to_xyz', 'xyz_to_lab', 'band_response', 'session_band_responses', 'white_xy', 'reflectance_basis', 'metameric_pair']

#: Working grid of estimated spectra: 380–730 nm, 10 nm (36 samples).
SHAPE = colour.SpectralShape(380, 730, 10)
#: Finer grid the simulator renders on (5 nm), so estimation on SHAPE meets a model mismatch.
FINE_SHAPE = colour.SpectralShape(380, 730, 5)
WAVELENGTHS_NM = np.asarray(SHAPE.wavelengths, dtype=np.float64)
OBSERVER = "CIE 1931 2 Degree Standard Observer"
#: Shortest SPD range a user's file must cover, nm (the CIE Y weight outside is < 0.2 %).
_MIN_RANGE_NM = (400.0, 700.0)


def quiet():
    ctx = colour.utilities.suppress_warnings(colour_usage_warnings=True, colour_warnings=True,
                                              python_warnings=True)
    return ctx


def _align(sd, shape=SHAPE, zero_outside=False) -> np.ndarray:
    """Values of a colour-science (multi-)spectral distribution on ``shape``, float64.

    Outside the data's range the values are held constant (CIE 15 recommends it), or set to 0
    with ``zero_outside`` (sensor sensitivities)."""
    kwargs = {"extrapolator_kwargs": {"method": "Constant", "left": 0.0, "right": 0.0}} if zero_outside else {}
    with quiet():
        return np.asarray(sd.copy().align(shape, **kwargs).values, dtype=np.float64)


# --------------------------------------------------------------------------- illuminants
def _illuminant_table() -> dict:
    """name -> colour-science SpectralDistribution: CIE illuminants, then other light sources."""
    table = dict(colour.SDS_LIGHT_SOURCES)
    table.update(colour.SDS_ILLUMINANTS)
    return table


def illuminant_names() -> list[str]:
    """Names accepted by :func:`illuminant_spd`: CIE A, D50, D65, FL1…FL12, FL3.x, LED-B1…LED-V2,
    HP…, and colour-science's measured light sources ("3-LED-1 (457/540/605)", "Incandescent", …)."""
    return sorted(_illuminant_table(), key=str.lower)


def _read_table(path, what: str, columns: str, error=IlluminantError) -> tuple[np.ndarray, np.ndarray]:
    """(wavelengths (L,), values (L, K)) of a CSV file of ``wavelength_nm,v1[,v2…]`` lines.

    The first line may be a header (not numbers); ``#`` starts a comment line. Checks: the file
    exists and is UTF-8 text, every line has the same number of numeric, finite cells, values are
    not negative, at least 3 lines, wavelengths increase and cover 400–700 nm, not all zero.
    """
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: {what} file not found; give a CSV file of '{columns}' lines")
    try:
        text = p.read_text("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{p}: cannot read the {what} file ({exc}); it must be a UTF-8 CSV text file") from exc
    rows, width, seen = [], None, False
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not any(cells) or cells[0].startswith("#"):
            continue
        first, seen = not seen, True
        try:
            numbers = [float(c) for c in cells]
        except ValueError:
            if first:
                continue  # a header line
            raise error(f"{p}, line {lineno}: {','.join(cells)!r} is not numbers '{columns}'") from None
        if len(numbers) < 2 or (width is not None and len(numbers) != width):
            raise error(f"{p}, line {lineno}: {len(numbers)} column(s); every line must be '{columns}'"
                        + (f" with {width} columns like the lines before" if width else ""))
        width = len(numbers)
        if not np.isfinite(numbers).all():
            raise error(f"{p}, line {lineno}: non-finite number; fix the file")
        if min(numbers[1:]) < 0:
            raise error(f"{p}, line {lineno}: negative value at {numbers[0]:g} nm; a {what} cannot be negative")
        rows.append(numbers)
    if len(rows) < 3:
        raise error(f"{p}: only {len(rows)} line(s) of numbers; a {what} file needs at least 3 "
                    f"'{columns}' lines covering 400–700 nm")
    data = np.array(rows)
    steps = np.diff(data[:, 0])
    if (steps <= 0).any():
        i = int(np.argmax(steps <= 0))
        raise error(f"{p}: wavelengths must increase, but {data[i + 1, 0]:g} nm follows "
                    f"{data[i, 0]:g} nm; sort the lines and remove duplicates")
    if data[0, 0] > _MIN_RANGE_NM[0] or data[-1, 0] < _MIN_RANGE_NM[1]:
        raise error(f"{p}: covers {data[0, 0]:g}–{data[-1, 0]:g} nm; a {what} must cover at least "
                    f"{_MIN_RANGE_NM[0]:g}–{_MIN_RANGE_NM[1]:g} nm (wavelengths in nm, not µm)")
    if not (data[:, 1:] > 0).any(axis=0).all():
        raise error(f"{p}: a column is zero everywhere; the file holds no {what}")
    return data[:, 0], data[:, 1:]


def read_spd_csv(path) -> tuple[np.ndarray, np.ndarray]:
    """(wavelengths nm, values) of a spectral power distribution file: CSV lines ``wavelength,value``.

    A first line that is not numbers is taken as a header; ``#`` starts a comment line.
    Raises :class:`IlluminantError` naming the file and line for anything else: missing file,
    fewer than three samples, non-numeric or non-finite numbers, other than two columns,
    wavelengths not increasing, negative power, all zero, or a range not covering 400–700 nm.
    """
    wl, values = _read_table(path, "spectral power distribution", "wavelength_nm,value")
    if values.shape[1] != 1:
        raise IlluminantError(f"{path}: {values.shape[1] + 1} columns; an SPD file has two, "
                              "'wavelength_nm,value'")
    return wl, values[:, 0]


def illuminant_spd(illuminant, shape=SHAPE) -> np.ndarray:
    """Relative spectral power of an illuminant on ``shape``, (n,) float64, maximum 1.

    ``illuminant``: a name of :func:`illuminant_names` (case-insensitive), a path to a CSV SPD
    file (:func:`read_spd_csv`), or an array already sampled on ``shape``.
    """
    if isinstance(illuminant, np.ndarray):
        values = np.asarray(illuminant, dtype=np.float64)
        if values.shape != (len(shape.wavelengths),) or not np.isfinite(values).all() or values.max() <= 0:
            raise IlluminantError(f"an illuminant array must hold {len(shape.wavelengths)} finite, "
                                  f"non-negative samples on {shape}, not shape {values.shape}")
        return values / values.max()
    text = str(illuminant)
    table = _illuminant_table()
    by_lower = {k.lower(): k for k in table}
    if text.lower() in by_lower:
        values = _align(table[by_lower[text.lower()]], shape)
    elif text.lower().endswith((".csv", ".txt")) or Path(text).exists():
        wl, val = read_spd_csv(text)
        with quiet():
            sd = colour.SpectralDistribution(val, wl, name=Path(text).name)
        values = _align(sd, shape)
    else:
        near = [n for n in table if n.lower().startswith(text.lower()[:2])][:12]
        raise IlluminantError(f"unknown illuminant {text!r}; give a name such as A, D50, D65, FL2, "
                              f"FL11, LED-B3 (see `glossscan illuminants`)"
                              + (f" — similar: {', '.join(near)}" if near else "")
                              + ", or a CSV file of 'wavelength,value' lines")
    values = np.clip(values, 0.0, None)
    return values / values.max()


# --------------------------------------------------------------------------- sensors, reflectances
def sensor_sensitivities(sensor, shape=SHAPE) -> np.ndarray:
    """Spectral sensitivities (n, C) of a sensor: a name in colour-science's
    ``MSDS_CAMERA_SENSITIVITIES`` ("Nikon 5100 (NPL)", "Sigma SDMerill (NPL)") or a CSV file
    of ``wavelength,c1,c2,…`` lines (zero outside its range)."""
    text = str(sensor)
    table = colour.MSDS_CAMERA_SENSITIVITIES
    if text in table:   # clipped: interpolation of the measured data overshoots below 0 by < 1e-3
        return np.clip(_align(table[text], shape, zero_outside=True), 0.0, None)
    if not Path(text).is_file():
        raise SpectralError(f"unknown sensor {text!r}: give one of {', '.join(table)} or a CSV file "
                            "of 'wavelength_nm,channel1,channel2,...' lines")
    wl, values = _read_table(text, "spectral sensitivity", "wavelength_nm,channel1,channel2,...",
                             error=SpectralError)
    return np.stack([np.interp(shape.wavelengths, wl, values[:, c], left=0.0, right=0.0)
                     for c in range(values.shape[1])], axis=1)


#: Reflectance data of colour-science used to train the Wiener prior: no ColorChecker among them
#: (the ColorChecker patches are the test set).
TRAINING_SETS = ("CIE 13.3 TCS01-TCS14", "NIST CQS 9.0 VS1-VS15", "PMC")


@lru_cache(maxsize=8)
def _reflectance_set(name: str, shape_key: tuple) -> tuple[tuple[str, ...], np.ndarray]:
    shape = colour.SpectralShape(*shape_key)
    if name == "training":
        sds = list(colour.quality.SDS_TCS.items()) + list(colour.quality.SDS_VS["NIST CQS 9.0"].items()) \
            + [(f"PMC {k}", v) for k, v in colour.SDS_COLOURCHECKERS["PMC"].items()]
    elif name in colour.SDS_COLOURCHECKERS:
        sds = list(colour.SDS_COLOURCHECKERS[name].items())
    else:
        raise SpectralError(f"unknown reflectance set {name!r}; give 'training' or one of "
                            f"{', '.join(colour.SDS_COLOURCHECKERS)}")
    values = np.array([_align(sd, shape) for _, sd in sds])
    values.setflags(write=False)
    return tuple(k for k, _ in sds), values


def reflectance_set(name="BabelColor Average", shape=SHAPE) -> tuple[tuple[str, ...], np.ndarray]:
    """(names, reflectances (M, n)) of a colour-science reflectance set: a ColorChecker of
    ``SDS_COLOURCHECKERS`` ("BabelColor Average", "ColorChecker N Ohta", "ISO 17321-1") or
    "training" (:data:`TRAINING_SETS`: 14 + 15 + 30 = 59 spectra)."""
    return _reflectance_set(name, (shape.start, shape.end, shape.interval))


# --------------------------------------------------------------------------- colorimetry
def observer_weights(illuminant, shape=SHAPE) -> np.ndarray:
    """(n, 3) weights W with ``XYZ = ρ @ W`` for reflectance ρ under ``illuminant``, CIE 1931 2°,
    normalised so that the perfect white diffuser has Y = 1 (colour-science's "Integration")."""
    E = illuminant_spd(illuminant, shape)
    cmfs = _align(colour.MSDS_CMFS[OBSERVER], shape)
    W = E[:, None] * cmfs
    return W / W[:, 1].sum()


def reflectance_to_xyz(reflectance, illuminant, shape=SHAPE) -> np.ndarray:
    """CIE XYZ (..., 3) of reflectances (..., n) under ``illuminant`` (perfect white: Y = 1)."""
    return np.asarray(reflectance, dtype=np.float64) @ observer_weights(illuminant, shape)


def white_xy(illuminant, shape=SHAPE) -> np.ndarray:
    """CIE xy chromaticity of the perfect white under ``illuminant``."""
    with quiet():
        return colour.XYZ_to_xy(observer_weights(illuminant, shape).sum(axis=0))


def xyz_to_lab(xyz, illuminant, shape=SHAPE) -> np.ndarray:
    """CIE L*a*b* of XYZ relative to the white of ``illuminant`` (an observer adapted to it)."""
    with quiet():
        return colour.XYZ_to_Lab(xyz, white_xy(illuminant, shape))


# --------------------------------------------------------------------------- bands
def band_response(sensor, lamp, filter_=None, shape=SHAPE) -> np.ndarray:
    """Effective responses (C, n) of the C channels of ``sensor`` under ``lamp`` (an illuminant
    name or SPD file), optionally through a filter (transmittance (n,) array or a CSV SPD file),
    each normalised to sum 1 so that the perfect white diffuser reads 1 (white calibration)."""
    r = sensor_sensitivities(sensor, shape) * illuminant_spd(lamp, shape)[:, None]
    if filter_ is not None:
        t = filter_ if isinstance(filter_, np.ndarray) else illuminant_spd(filter_, shape)
        r = r * np.asarray(t, dtype=np.float64)[:, None]
    sums = r.sum(axis=0)
    if (sums <= 0).any():
        raise SpectralError(f"sensor {sensor!r} under lamp {lamp!r} has a channel with no response")
    return (r / sums).T


def session_band_responses(session, shape=SHAPE) -> tuple[np.ndarray, list[str], list]:
    """(responses (N, n), band labels, passes used) of a session's passes that carry ``band``.

    Each such pass gives its C channels as C bands. A pass's ``band`` is either
    ``{"response": "file.csv"}`` (columns wavelength_nm then one effective response per channel)
    or ``{"sensor": …, "lamp": …, "filter": …}`` (names or CSV files inside the session folder).
    """
    from ..session import inside_folder
    rows, labels, used = [], [], []
    for p in session.passes:
        band = getattr(p, "band", None)
        if not band:
            continue
        where = f"passes[{p.index}].band"

        def resolve(value):
            value = str(value)
            return str(inside_folder(session.root, value, where)) if value.lower().endswith((".csv", ".txt")) else value
        try:
            if "response" in band:
                r = sensor_sensitivities(resolve(band["response"]), shape).T
                r = r / r.sum(axis=1, keepdims=True)
            else:
                if "sensor" not in band or "lamp" not in band:
                    raise SpectralError(f"{where}: give either 'response' or both 'sensor' and 'lamp'")
                filt = band.get("filter")
                r = band_response(resolve(band["sensor"]), resolve(band["lamp"]),
                                  None if filt is None else resolve(filt), shape)
        except IlluminantError as exc:
            raise SpectralError(f"{where}: {exc}") from exc
        if r.shape[0] != session.channels:
            raise SpectralError(f"{where}: {r.shape[0]} response channel(s) but the images have "
                                f"{session.channels}")
        name = band.get("name", p.file.name)
        rows.append(r)
        labels += [f"{name}:{c}" for c in range(r.shape[0])]
        used.append(p)
    if not rows:
        raise SpectralError(f"{session.root}: no pass carries 'band' information; multi-band "
                            "estimation needs each pass's spectral response (sensor and lamp, or a response CSV)")
    return np.vstack(rows), labels, used


# --------------------------------------------------------------------------- metamers
def reflectance_basis(k=10, shape=SHAPE) -> tuple[np.ndarray, np.ndarray]:
    """(mean (n,), basis (n, k)): the first ``k`` principal components of the training
    reflectances (:data:`TRAINING_SETS`) on ``shape``."""
    T = reflectance_set("training", shape)[1]
    mean = T.mean(axis=0)
    _, _, vt = np.linalg.svd(T - mean, full_matrices=False)
    return mean, vt[:k].T


def metameric_pair(equal="D65", differ="A", blind=None, base=None, k=10, bounds=(0.02, 0.95),
                   trials=4000, seed=0, shape=SHAPE) -> tuple[np.ndarray, np.ndarray]:
    """Two reflectances (n,) with identical CIE XYZ under ``equal`` and as different as the basis
    allows (largest ΔE2000) under ``differ``, built from basis spectra.

    ρ₂ = ρ₁ + B c with B the first ``k`` principal components of the training reflectances and c
    in the null space of the observer under ``equal`` (and of the responses ``blind`` (M, n),
    e.g. an RGB scanner's, which then reads both alike); ρ₁ = ``base`` (default: the training
    mean). c is the best of ``trials`` random null-space directions (fixed ``seed``), each scaled
    to the largest step keeping ρ₂ within ``bounds``.
    """
    mean, B = reflectance_basis(k, shape)
    rho1 = mean if base is None else np.asarray(base, dtype=np.float64)
    A = observer_weights(equal, shape).T @ B
    if blind is not None:
        A = np.vstack([A, np.asarray(blind, dtype=np.float64) @ B])
    _, sv, vt = np.linalg.svd(A)
    null = vt[int((sv > 1e-10 * sv[0]).sum()):].T                  # (k, d)
    if null.shape[1] == 0:
        raise SpectralError(f"no metamers in a {k}-spectrum basis with {A.shape[0]} constraints; raise k")
    rng = np.random.default_rng(seed)
    t = rng.standard_normal((trials, null.shape[1]))
    delta = (t @ null.T) @ B.T                                       # (trials, n)
    lo, hi = bounds
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(delta > 0, (hi - rho1) / delta, np.inf)
        down = np.where(delta < 0, (lo - rho1) / delta, np.inf)
    scale = np.minimum(up, down).min(axis=1)
    rho2 = rho1 + scale[:, None] * delta
    lab = lambda r: xyz_to_lab(reflectance_to_xyz(r, differ, shape), differ, shape)  # noqa: E731
    with quiet():
        de = colour.delta_E(lab(rho1), lab(rho2), method="CIE 2000")
    return rho1, rho2[int(np.argmax(de))]
