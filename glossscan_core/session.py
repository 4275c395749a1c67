"""Session folders (session.json, format version 1) and calibrated reading of their passes.

A session folder holds ``session.json`` and the image files it names: one file per scanner
pass, each under one light, optionally with a white reference and a dark frame. The JSON
schema is ``glossscan_core/schemas/session-v1.schema.json``. :func:`load_session` is its one
reader and :func:`write_session` its one writer.

Calibrated values follow docs/conventions.md: a Lambertian surface of albedo ρ and normal n under the
light direction s reads ``ρ·max(0, n·s)``. An integer file's code c becomes ``c / max_code``
and is decoded by the session's transfer ("linear" or "srgb"); float files are linear. Per
pass, with a white reference W (reflectance ρ_w) and a dark frame D (default 0)::

    v = (raw − D) / (W − D) · ρ_w · s_z        # a flat white reads ρ_w·s_z

and without a white reference ``v = (raw − D) / intensity`` (the file is already normalised,
as the simulator writes it). A pixel is *clipped* where any channel of the pass or of its
white reference reaches the saturation level, or where the white reference is not brighter
than the dark frame in some channel.
"""

from __future__ import annotations

import json
import math
import re
import stat
from dataclasses import dataclass, field
from datetime import datetime
from functools import lru_cache
from importlib import resources
from pathlib import Path, PurePosixPath, PureWindowsPath

import jsonschema
import numpy as np

from .errors import (CONTROL_CHARACTERS, GlossScanError, ImageError, ImageMismatchError, LightDirectionError,
                     SessionError, one_line)
from .image_rows import ImageRows, open_rows
from .imageio import probe_layout, atomic_write_text, read_image

__all__ = ["Light", "Pass", "Session", "PassReader", "load_session", "open_pass",
           "check_session", "describe_session", "session_document", "write_session",
           "SESSION_FILE", "FORMAT", "VERSION", "SUPPORTED_VERSIONS"]

SESSION_FILE = "session.json"
FORMAT = "glossscan-session"
VERSION = 1  # the version write_session writes
SUPPORTED_VERSIONS = (1,)
UNIT_TOLERANCE = 1e-3  # allowed | |s| − 1 | of a light direction
MIN_SIDE_PX = 8  # the smallest image side a session may have, pixels
MAX_DOCUMENT_BYTES = 16 << 20  # largest session.json read
MAX_DEPTH = 64  # deepest nesting of arrays and objects in session.json
MAX_INT_DIGITS = 30  # longest integer in session.json, digits
MAX_NAME_BYTES = 255  # longest folder or file name in a path (UTF-8 bytes), as most file systems allow
MAX_PATH_BYTES = 1024  # longest path of a session's file, relative to its folder (UTF-8 bytes)
MAX_LISTED = 5  # problems listed in one message
_BAND_PIXELS = 1 << 17  # pixels per internal band of PassReader.read


# --------------------------------------------------------------------------- data model
@dataclass(frozen=True, eq=False)
class Light:
    """A light of one pass.

    direction : (3,) float64 unit vector from the surface toward the light, sheet frame
        (x right, y up the image, z toward the sensor; z > 0), read-only.
    intensity : scale of an uncalibrated pass (no white reference), in pixel units.
    name : free label ("" when the session gives none).
    """

    direction: np.ndarray
    intensity: float = 1.0
    name: str = ""

    def __eq__(self, other):
        return isinstance(other, Light) and np.array_equal(self.direction, other.direction) \
            and (self.intensity, self.name) == (other.intensity, other.name)

    def __hash__(self):
        return hash((tuple(self.direction.tolist()), self.intensity, self.name))

    @property
    def elevation_deg(self) -> float:
        """Angle of the light above the sheet plane, degrees (90 = straight above)."""
        return math.degrees(math.asin(min(1.0, float(self.direction[2]))))

    @property
    def azimuth_deg(self) -> float:
        """Angle in the sheet plane from +x toward +y (up the image), degrees in [0, 360)."""
        return math.degrees(math.atan2(self.direction[1], self.direction[0])) % 360.0


@dataclass(frozen=True)
class Pass:
    """One scanner pass. Paths are absolute; ``dark`` is the effective dark frame (the pass's
    own, else the session's). ``saturation`` is as written in session.json (None: default)."""

    index: int
    file: Path
    role: str
    light: Light
    white: Path | None = None
    dark: Path | None = None
    rotation: int = 0
    saturation: float | None = None
    #: spectral response of the channels (session.json ``band``: sensor/lamp/filter or response), or None
    band: dict | None = field(default=None, compare=False, hash=False)
    #: the map onto the reference pass found at acquisition (session.json ``registration``,
    #: :mod:`glossscan_core.registration`), or None
    registration: dict | None = field(default=None, compare=False, hash=False)

    @property
    def rotation_deg(self) -> int:
        """Degrees the sheet was turned on the platen for this pass (0/90/180/270, counter-clockwise
        as seen from the sensor): the file shows the sheet turned by this angle."""
        return self.rotation

    @property
    def sheet_direction(self) -> np.ndarray:
        """Light direction in the sheet frame, (3,) float64: ``light.direction`` (scanner frame, as
        in session.json) turned back about z by ``rotation``, i.e. R_z(−rotation)·s. Equal to
        ``light.direction`` for an unrotated pass."""
        if not self.rotation:
            return self.light.direction
        a = math.radians(-self.rotation)
        c, s = round(math.cos(a)), round(math.sin(a))  # exact for multiples of 90°
        x, y, z = self.light.direction
        return np.array([c * x - s * y, s * x + c * y, z])


@dataclass(frozen=True)
class Session:
    """A validated session. ``height``, ``width`` (pixels) and ``channels`` are shared by every
    image; ``document`` is the parsed session.json."""

    root: Path
    dpi: float
    passes: tuple[Pass, ...]
    white_reflectance: float
    transfer: str
    height: int
    width: int
    channels: int
    document: dict = field(hash=False, compare=False, repr=False)
    #: colour-correction JSON named by session.json (``colour_correction``), absolute, or None
    colour_correction: Path | None = field(default=None, compare=False)

    @property
    def diffuse_passes(self) -> tuple[Pass, ...]:
        """Passes lit by a lamp (role "diffuse")."""
        return tuple(p for p in self.passes if p.role == "diffuse")

    @property
    def specular_passes(self) -> tuple[Pass, ...]:
        """Passes lit by the near-coaxial reflector (role "specular")."""
        return tuple(p for p in self.passes if p.role == "specular")

    @property
    def pixel_pitch_mm(self) -> float:
        """Size of one pixel on the sheet, millimetres (25.4 / dpi)."""
        return 25.4 / self.dpi


# --------------------------------------------------------------------------- loading
class _Problems:
    """Raise the first problem (load_session) or collect them all (check_session)."""

    def __init__(self, collect: bool):
        self.collect, self.messages = collect, []

    def add(self, exc: GlossScanError) -> None:
        if not self.collect:
            raise exc
        self.messages.append(one_line(str(exc)))


class _BadNumber:
    """A JSON number that is kept out of the document: not finite as a float (1e400, NaN,
    Infinity) or an integer of more than :data:`MAX_INT_DIGITS` digits. :func:`_bad_value` names its field."""

    def __init__(self, text: str):
        self.text = text


def _finite_float(text: str):
    value = float(text)
    return value if math.isfinite(value) else _BadNumber(text)


def _short_int(text: str):
    return int(text) if len(text.lstrip("-")) <= MAX_INT_DIGITS else _BadNumber(text)


def show(value, limit: int = 60) -> str:
    """``value`` as it may appear in a one-line message: its ASCII repr (newlines, NUL bytes and lone
    surrogates escaped), cut to ``limit`` characters."""
    text = ascii(value)
    return text if len(text) <= limit else f"{text[:limit - 5]}…{text[-4:]} ({len(text)} characters)"


def _listed(lines: list[str]) -> str:
    """Problems joined on one line, at most :data:`MAX_LISTED` of them."""
    more = f"; … and {len(lines) - MAX_LISTED} more" if len(lines) > MAX_LISTED else ""
    return "; ".join(lines[:MAX_LISTED]) + more


@lru_cache(maxsize=None)
def _validator() -> jsonschema.protocols.Validator:
    text = (resources.files("glossscan_core") / "schemas" / "session-v1.schema.json").read_text("utf-8")
    return jsonschema.Draft202012Validator(json.loads(text))


def _join(where: str, key) -> str:
    if isinstance(key, int):
        return f"{where}[{key}]"
    key = key if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key) else show(key, 40)
    return key if where == "(top level)" else f"{where}.{key}"


def _json_path(parts) -> str:
    out = "(top level)"
    for part in parts:
        out = _join(out, part)
    return out


def _schema_message(error) -> str:
    """One schema violation as "field: what is wrong" on one line, the offending value shortened, with
    the field's range where it has one."""
    text = one_line(error.message)
    if len(text) > 200:
        text = f"{text[:120]}…{text[-60:]}"
    sub = error.schema
    low = sub.get("minimum", sub.get("exclusiveMinimum"))
    high = sub.get("maximum", sub.get("exclusiveMaximum"))
    if error.validator in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum") and None not in (low, high):
        text += f" (give a value in {'(' if 'exclusiveMinimum' in sub else '['}{low:g}, {high:g}" \
                f"{')' if 'exclusiveMaximum' in sub else ']'})"
    elif error.validator == "maxLength":
        text += f" (at most {error.validator_value} characters)"
    return f"{_json_path(error.absolute_path)}: {text}"


def _schema_problems(doc) -> list[str]:
    """"field: message" for every place where ``doc`` breaks the session schema, sorted by field."""
    errors = sorted(_validator().iter_errors(doc), key=lambda e: list(map(str, e.absolute_path)))
    return [_schema_message(e) for e in errors]


def _iso_time(text: str) -> bool:
    """Whether ``text`` is an ISO 8601 time (a trailing Z for UTC allowed)."""
    try:
        datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        return False
    return True


def _nesting(text: str) -> tuple[int, str]:
    """Deepest nesting of arrays and objects in JSON ``text`` (brackets inside strings not counted),
    and, when it is over :data:`MAX_DEPTH`, the top-level field where it is ("" otherwise)."""
    blank = _JSON_STRING.sub(lambda m: '"' + " " * (len(m.group()) - 2) + '"', text)   # same offsets
    code = np.frombuffer(blank.encode("utf-32-le", "surrogatepass"), np.uint32)
    step = np.zeros(code.size, np.int8)
    step[(code == ord("[")) | (code == ord("{"))] = 1
    step[(code == ord("]")) | (code == ord("}"))] = -1
    depth = np.cumsum(step, dtype=np.int32)
    deepest = int(np.argmax(depth)) if depth.size else 0
    if not depth.size or depth[deepest] <= MAX_DEPTH:
        return (int(depth[deepest]) if depth.size else 0), ""
    colons = np.flatnonzero((code[:deepest] == ord(":")) & (depth[:deepest] == 1))   # after top-level keys
    keys = [m for m in _JSON_STRING.finditer(text, 0, int(colons[-1]))] if colons.size else []
    return int(depth[deepest]), keys[-1].group()[1:-1] if keys else ""


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.S)


def _bad_value(doc) -> str | None:
    """What is wrong with the first value no field may hold, naming the field: a number that is not
    finite or too long (:class:`_BadNumber`), a key or string that is not valid Unicode (a lone
    surrogate); or None."""
    stack = [(doc, "(top level)")]
    surrogate = ("holds a lone surrogate (\\ud800–\\udfff), which is not text; write it as a valid "
                 "Unicode string")
    while stack:
        value, where = stack.pop()
        if isinstance(value, dict):
            for key, item in value.items():
                if not _is_unicode(key):
                    return f"{where}: the key {show(key, 40)} {surrogate}"
                stack.append((item, _join(where, key)))
        elif isinstance(value, list):
            stack.extend((item, f"{where}[{i}]") for i, item in reversed(list(enumerate(value))))
        elif isinstance(value, str) and not _is_unicode(value):
            return f"{where}: {show(value, 40)} {surrogate}"
        elif isinstance(value, _BadNumber):
            number = value.text if len(value.text) <= 40 else f"{value.text[:30]}… ({len(value.text)} characters)"
            return (f"{where}: the number {number} is not finite or has more than {MAX_INT_DIGITS} "
                    "digits; give a finite number in the field's range (docs/session-format.md)")
    return None


def _is_unicode(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _read_document(root: Path, problems: _Problems) -> tuple[Path, dict | None]:
    """Find and parse session.json; check format and version; validate against the schema."""
    if _is_file(root) and root.name == SESSION_FILE:
        root = root.parent
    if not _is_dir(root):
        raise SessionError(f"session folder {root} does not exist (or is not a folder); "
                           f"give the folder that holds {SESSION_FILE}")
    path = root / SESSION_FILE
    if not _is_file(path):
        what = (f" (its {SESSION_FILE} is a folder)" if _is_dir(path) else
                f" (its {SESSION_FILE} is a broken symbolic link or a link loop)" if path.is_symlink() else "")
        raise SessionError(f"{root} holds no {SESSION_FILE}{what}: not a GlossScan session folder; record a "
                           "session first or give the right folder")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_DOCUMENT_BYTES + 1)
        if len(data) > MAX_DOCUMENT_BYTES:
            raise SessionError(f"{path} is larger than {MAX_DOCUMENT_BYTES >> 20} MiB; a session.json is a "
                               "few kilobytes: move bulky data out of \"metadata\" into files")
        text = data.decode("utf-8-sig")
        depth, key = _nesting(text)
        if depth > MAX_DEPTH:
            where = f"{show(key, 40)[1:-1]}: " if key else ""
            raise SessionError(f"{path}: {where}arrays and objects nested {depth} deep (at most {MAX_DEPTH}); "
                               "flatten the data or keep it in a file of its own")
        doc = json.loads(text, parse_float=_finite_float, parse_int=_short_int, parse_constant=_BadNumber)
    except json.JSONDecodeError as exc:
        raise SessionError(f"{path} is not valid JSON: {exc.msg} at line {exc.lineno}, "
                           f"column {exc.colno}; fix the file") from exc
    except UnicodeDecodeError as exc:
        raise SessionError(f"{path} is not UTF-8 text (byte {exc.start} is not UTF-8); "
                           "save session.json as UTF-8") from exc
    except RecursionError as exc:
        raise SessionError(f"{path}: arrays and objects nested too deep (at most {MAX_DEPTH})") from exc
    except OSError as exc:
        raise SessionError(f"{path} cannot be read ({exc.strerror or type(exc).__name__}); check its "
                           "permissions") from exc
    if not isinstance(doc, dict):
        raise SessionError(f"{path}: the top level must be a JSON object, not {type(doc).__name__}")
    bad = _bad_value(doc)
    if bad is not None:
        raise SessionError(f"{path}: {bad}")
    if doc.get("format") != FORMAT:
        raise SessionError(f"{path}: \"format\" is {show(doc.get('format'), 40)}, expected {FORMAT!r}; "
                           "this is not a GlossScan session file")
    version = doc.get("version")
    if isinstance(version, bool) or version not in SUPPORTED_VERSIONS:
        raise SessionError(f"{path}: session format version {show(version, 40)} is not supported; this "
                           f"glossscan_core reads version(s) {', '.join(map(str, SUPPORTED_VERSIONS))}"
                           " (update glossscan_core or re-export the session)")
    lines = _schema_problems(doc)
    if lines and problems.collect:
        problems.messages += [f"{path}: {line}" for line in lines]
        return root, None
    if lines:
        raise SessionError(f"{path} does not match the session schema; fix these fields "
                           "(docs/session-format.md gives each one's type and range): " + _listed(lines))
    return root, doc


def _kind(path: Path) -> str:
    """"file" (regular), "folder", "other" (pipe, socket, device), or "missing" (also when it cannot
    be looked at: a link loop, a folder that cannot be searched)."""
    try:
        mode = path.stat().st_mode
    except (OSError, ValueError):
        return "missing"
    return "file" if stat.S_ISREG(mode) else "folder" if stat.S_ISDIR(mode) else "other"


def _is_file(path: Path) -> bool:
    return _kind(path) == "file"


def _is_dir(path: Path) -> bool:
    return _kind(path) == "folder"


def _name_problem(rel: str) -> str | None:
    """Why ``rel`` cannot be a file name of a session (NUL or control characters, too long), or None."""
    if "\x00" in rel:
        return "holds a NUL byte"
    if CONTROL_CHARACTERS.search(rel):
        return "holds a control character (a line break, tab, ...)"
    try:
        size = len(rel.encode("utf-8"))
    except UnicodeEncodeError:
        return "holds a lone surrogate, which is not text"
    if size > MAX_PATH_BYTES:
        return f"is {size} bytes long (at most {MAX_PATH_BYTES})"
    longest = max(len(part.encode("utf-8")) for part in re.split(r"[/\\]", rel))
    if longest > MAX_NAME_BYTES:
        return f"has a name of {longest} bytes (at most {MAX_NAME_BYTES} per folder or file name)"
    return None


def inside_folder(root: Path, rel: str, where: str) -> Path:
    """Absolute path of ``rel`` inside ``root`` (already resolved), or SessionError."""
    why = _name_problem(rel)
    if why:
        raise SessionError(f"{where}: the path {show(rel)} {why}; rename the file and give its new name")
    if PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).anchor:
        raise SessionError(f"{where}: {show(rel)} is an absolute path; give paths relative to the "
                           f"session folder {root}")
    try:
        full = (root / rel).resolve()
    except (OSError, RuntimeError) as exc:   # RuntimeError: a symbolic-link loop
        raise SessionError(f"{where}: the path {show(rel)} cannot be followed (a symbolic-link loop, or "
                           f"{type(exc).__name__}); replace the link by the file") from exc
    if not full.is_relative_to(root):
        raise SessionError(f"{where}: {show(rel)} leads outside the session folder {root} "
                           f"(to {full}); keep every image inside the session folder")
    return full


def _light(raw: dict, where: str) -> Light:
    s = np.asarray(raw["direction"], dtype=np.float64)
    length = float(np.linalg.norm(s))
    if abs(length - 1.0) > UNIT_TOLERANCE:
        raise LightDirectionError(f"{where}.direction {s.tolist()} has length {length:.6g}, not 1 "
                                  f"(tolerance {UNIT_TOLERANCE:g}); give the unit vector toward the "
                                  "light, e.g. [0, -0.7071, 0.7071] for a lamp at 45°")
    if s[2] <= 0:
        raise LightDirectionError(f"{where}.direction {s.tolist()} has z = {s[2]:.4g} <= 0: the "
                                  "light is at or below the sheet; z points from the sheet to the "
                                  "sensor and must be positive")
    s = s / length
    s.setflags(write=False)
    return Light(s, float(raw.get("intensity", 1.0)), str(raw.get("name", "")))


def _session_root(root) -> Path:
    """The absolute session folder (or session.json) ``root`` names, or SessionError."""
    try:
        return Path(root).expanduser().resolve()
    except (TypeError, ValueError, OSError, RuntimeError) as exc:   # NUL byte, link loop, no home
        raise SessionError(f"the session path {show(str(root))} cannot be used ({type(exc).__name__}); "
                           "give the folder that holds session.json") from exc


def _load(root, problems: _Problems) -> Session | None:
    try:
        root, doc = _read_document(_session_root(root), problems)
    except SessionError as exc:
        problems.add(exc)
        return None
    if doc is None:
        return None
    created = doc.get("created")
    if created is not None and not _iso_time(created):
        problems.add(SessionError(f"{root / SESSION_FILE}: \"created\" {created!r} is not an "
                                  "ISO 8601 time such as 2026-12-12T12:00:00Z"))

    def locate(rel, where, image=True):
        try:
            full = None if rel is None else inside_folder(root, rel, where)
        except SessionError as exc:
            problems.add(exc)
            return None
        kind = "missing" if full is None or not image else _kind(full)
        if kind in ("folder", "other"):   # (reading a pipe would wait forever)
            what = "a folder" if kind == "folder" else "not a regular file (a pipe, socket or device)"
            problems.add(SessionError(f"{where}: {show(rel)} is {what}, not an image file; give the image "
                                      "file's path"))
            return None
        return full

    session_dark = locate(doc.get("dark"), "dark")
    images = {} if session_dark is None else {"dark": session_dark}  # field -> path
    passes = []
    turned = set()  # image fields of passes turned by 90° or 270° (size may be swapped)
    for i, raw in enumerate(doc["passes"]):
        where = f"passes[{i}]"
        try:
            light = _light(raw["light"], f"{where}.light")
        except LightDirectionError as exc:
            problems.add(exc)
            light = None
        paths = {k: locate(raw.get(k), f"{where}.{k}") for k in ("file", "white", "dark")}
        images.update({f"{where}.{k}": v for k, v in paths.items() if v is not None})
        rotation = raw.get("rotation_deg", raw.get("rotation", 0))
        if "rotation" in raw and "rotation_deg" in raw and raw["rotation"] != raw["rotation_deg"]:
            problems.add(SessionError(f"{where}: rotation {raw['rotation']} and rotation_deg "
                                      f"{raw['rotation_deg']} disagree; give only rotation_deg"))
        if rotation in (90, 270):  # the files of this pass show the sheet with width and height swapped
            turned.update(f"{where}.{k}" for k, v in paths.items() if v is not None)
        if light is not None and paths["file"] is not None:
            passes.append(Pass(i, paths["file"], raw["role"], light, paths["white"],
                               paths["dark"] or session_dark, int(rotation),
                               raw.get("saturation"), band=raw.get("band"), registration=raw.get("registration")))

    probes = {}  # path -> (h, w, c, is_float); probe each file once
    for where, path in images.items():
        if path not in probes:
            try:
                probes[path] = probe_layout(path)
            except ImageError as exc:
                problems.add(ImageError(f"{where}: {exc}"))
                probes[path] = None
    known = [(w, p) for w, p in images.items() if probes[p] is not None]
    # Reference size: the first pass file if readable, else the first readable image.
    ref = next(((w, p) for w, p in known if w.endswith(".file")), known[0] if known else None)
    if ref is not None:
        rh, rw, rc, _ = probes[ref[1]]
        if min(rh, rw) < MIN_SIDE_PX:
            problems.add(SessionError(
                f"{ref[0]} {show(ref[1].name)} is {rw} × {rh} px; a session's images must be at least "
                f"{MIN_SIDE_PX} × {MIN_SIDE_PX} px (scan a larger area)"))
        for where, path in known:
            h, w, c, _ = probes[path]
            if where in turned and (w, h) == (rh, rw):
                h, w = w, h
            if (h, w) != (rh, rw):
                problems.add(ImageMismatchError(
                    f"{where} {path.name} is {w} × {h} px (width × height) but {ref[0]} "
                    f"{ref[1].name} is {rw} × {rh} px; every image of a session must have the "
                    "same size (crop or rescan)"))
            elif c != rc:
                problems.add(ImageMismatchError(
                    f"{where} {path.name} has {c} channel(s) but {ref[0]} {ref[1].name} has {rc}; "
                    "every image of a session must have the same channel count"))
    pass_files = {p.file for p in passes}
    for p in passes:
        if p.registration and locate(p.registration["reference"], f"passes[{p.index}].registration.reference",
                                     image=False) not in pass_files | {None}:
            problems.add(SessionError(
                f"passes[{p.index}].registration.reference {show(p.registration['reference'])} is not the file "
                "of a pass of this session; it must name the pass this one was registered to"))
        ints = [f for f in (p.file, p.white) if probes.get(f) is not None and not probes[f][3]]
        if p.saturation is not None and p.saturation > 1 and ints:
            problems.add(SessionError(
                f"passes[{p.index}].saturation {p.saturation:g} is above 1, but {show(ints[0].name)} is "
                "an integer file, whose saturation is a fraction of full scale (e.g. 0.98)"))
    if problems.messages or ref is None:
        return None
    correction = locate(doc.get("colour_correction"), "colour_correction", image=False)
    if correction is not None:
        why = _correction_problem(correction)
        if why:
            from .colorimetry.correction import MAKE_ONE
            problems.add(SessionError(f"colour_correction: {show(doc['colour_correction'])} {why}; {MAKE_ONE}, "
                                      "or remove the entry"))
    if problems.messages:
        return None
    return Session(root, float(doc["dpi"]), tuple(passes), float(doc.get("white_reflectance", 1.0)),
                   doc.get("transfer", "linear"), rh, rw, rc, doc, colour_correction=correction)


def _correction_problem(path: Path) -> str | None:
    """Why ``path`` is not a GlossScan colour-correction file, or None."""
    kind = _kind(path)
    if kind != "file":
        return {"folder": "is a folder, not a file", "other": "is not a regular file"}.get(
            kind, "is not found in the session folder")
    from .colorimetry.correction import correction_problem   # colour-science: imported only here
    why = correction_problem(path)
    return None if why is None else f"is {why}" if why.startswith(("a ", "an ")) else f"is not usable: {why}"


def load_session(root) -> Session:
    """Load and validate a session folder (or its session.json).

    Checks the schema and the meaning (unit light directions above the sheet, paths inside the
    folder, readable image headers of equal size and channel count) without decoding pixels.

    Raises
    ------
    SessionError, LightDirectionError, ImageMismatchError, ImageError
        On the first problem found; :func:`check_session` lists them all.
    """
    try:
        session = _load(root, _Problems(collect=False))
    except GlossScanError as exc:   # every message on one line, whatever a file name holds
        message = one_line(str(exc))
        if message != str(exc):
            raise type(exc)(message) from exc
        raise
    assert session is not None
    return session


def check_session(root, decode: bool = True) -> list[str]:
    """Every problem of a session folder, as messages (empty when it is fine); never raises.

    With ``decode`` (default) every image is also decoded once, which finds corrupt pixel
    data and non-finite values that the headers cannot show.
    """
    problems = _Problems(collect=True)
    try:
        session = _load(root, problems)
        if session is not None and decode:
            doc = session.document
            files = {inside_folder(session.root, doc["dark"], "dark")} if "dark" in doc else set()
            for p in session.passes:
                files |= {f for f in (p.file, p.white, p.dark) if f is not None}
            for f in sorted(files):
                try:
                    read_image(f)
                except GlossScanError as exc:
                    problems.add(exc)
    except Exception as exc:  # a bug must not hide the other findings from `glossscan info`
        problems.messages.append(f"{show(str(root))}: glossscan could not finish checking this session (an "
                                 f"internal {type(exc).__name__}); please report it with its session.json")
    return problems.messages


# --------------------------------------------------------------------------- writing
def session_document(dpi: float, **fields) -> dict:
    """A session.json document: ``format``, ``version`` and ``dpi`` (pixels per inch) first,
    then ``fields`` in the order given (``passes``, ``device``, ``metadata``, ... as in the schema).
    Nothing is checked here; :func:`write_session` checks it."""
    return {"format": FORMAT, "version": VERSION, "dpi": dpi, **fields}


def _json_problems(value, where: str, out: list[str], depth: int = 0) -> None:
    """Values json.dumps cannot write, or that the reader refuses (non-finite numbers, nesting deeper
    than :data:`MAX_DEPTH`)."""
    if isinstance(value, (dict, list, tuple)) and depth >= MAX_DEPTH:
        out.append(f"{where}: nested deeper than {MAX_DEPTH} arrays and objects; keep such data in a file of its own")
    elif isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, (str, int, float, bool)) and key is not None:
                out.append(f"{where}: key {show(key)} ({type(key).__name__}) is not a JSON object key")
            else:
                _json_problems(item, _join(where, str(key)), out, depth + 1)
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _json_problems(item, f"{where}[{i}]", out, depth + 1)
    elif isinstance(value, float):
        if not math.isfinite(value):
            out.append(f"{where}: {value!r} is not a finite number (session.json holds finite numbers only)")
    elif value is not None and not isinstance(value, (str, int)):
        out.append(f"{where}: {type(value).__name__} {show(value)} is not a JSON value; give a str, int, "
                   "float, bool, None, list or dict (e.g. float(x), x.tolist())")


def _meaning_problems(root: Path, doc: dict) -> list[str]:
    """What load_session would refuse in the document itself (the image files are not looked at):
    light directions, paths leaving the folder, the ``created`` time, rotation against rotation_deg."""
    out = []
    if "created" in doc and not _iso_time(doc["created"]):
        out.append(f"created: {doc['created']!r} is not an ISO 8601 time such as 2026-12-12T12:00:00Z")
    paths = [(doc[k], k) for k in ("dark", "colour_correction") if k in doc]
    for i, raw in enumerate(doc["passes"]):
        where = f"passes[{i}]"
        try:
            _light(raw["light"], f"{where}.light")
        except LightDirectionError as exc:
            out.append(str(exc))
        paths += [(raw[k], f"{where}.{k}") for k in ("file", "white", "dark") if k in raw]
        if "rotation" in raw and "rotation_deg" in raw and raw["rotation"] != raw["rotation_deg"]:
            out.append(f"{where}: rotation {raw['rotation']} and rotation_deg {raw['rotation_deg']} "
                       "disagree; give only rotation_deg")
    for rel, where in paths:
        try:
            inside_folder(root, rel, where)
        except SessionError as exc:
            out.append(str(exc))
    return out


def write_session(folder, document: dict) -> Path:
    """Write ``document`` as ``folder/session.json`` (2-space indented JSON, ASCII, one trailing
    newline), atomically; returns the file's path.

    The document is checked first, as :func:`load_session` will read it: JSON values only and
    finite numbers, the schema (session-v1.schema.json), unit light directions above the sheet,
    paths relative to and inside ``folder``, an ISO 8601 ``created``. The image files are not
    looked at (they may be written later). ``folder`` must exist.

    Raises SessionError naming every problem; then nothing is written and an existing
    session.json stays as it was.
    """
    folder = Path(folder)
    path = folder / SESSION_FILE
    if not folder.is_dir():
        raise SessionError(f"{path} not written: the session folder {folder} does not exist (or is not "
                           "a folder); create it first")
    if not isinstance(document, dict):
        raise SessionError(f"{path} not written: the document must be a dict (a JSON object), "
                           f"not {type(document).__name__}")
    problems: list[str] = []
    _json_problems(document, "(top level)", problems)
    if not problems:
        text = json.dumps(document, indent=2) + "\n"
        # checked as it will be read back (tuples become lists, long integers refused, ...)
        parsed = json.loads(text, parse_float=_finite_float, parse_int=_short_int, parse_constant=_BadNumber)
        bad = _bad_value(parsed)
        problems = [bad] if bad else _schema_problems(parsed) or _meaning_problems(folder.resolve(), parsed)
    if problems:
        raise SessionError(one_line(f"{path} not written: the session document is invalid; fix these fields "
                                    "(docs/session-format.md gives each one's type and range): " + _listed(problems)))
    atomic_write_text(path, text)
    return path


# --------------------------------------------------------------------------- pixels
def _srgb_decode(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding (electro-optical transfer), values in [0, 1]."""
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


@lru_cache(maxsize=8)
def _lut(max_code: int, transfer: str) -> np.ndarray:
    """Code -> linear value table, float32, read-only."""
    v = np.arange(max_code + 1, dtype=np.float64) / max_code
    lut = (_srgb_decode(v) if transfer == "srgb" else v).astype(np.float32)
    lut.setflags(write=False)
    return lut


class PassReader:
    """Calibrated values of one pass, read in bands of rows.

    The pass, white and dark files are opened at construction (headers checked, float values
    checked band by band) and each band is read from them when asked for
    (:func:`glossscan_core.image_rows.open_rows`): an uncompressed TIFF's rows straight from the
    file, a compressed TIFF or an EXR decoded once into an anonymous temporary file (``TMPDIR``)
    and read from there. Reading a pass band by band holds one band, whatever the sheet's size;
    :meth:`read` converts only the band asked for.
    """

    def __init__(self, session: Session, p: Pass):
        self.session, self.pass_ = session, p
        self._turned = False
        if p.rotation in (90, 270) and session.height != session.width:
            self._turned = probe_layout(p.file)[:2] == (session.width, session.height)
        images = {}
        for which in ("file", "white", "dark"):
            path = getattr(p, which)
            if path is None:
                continue
            try:
                img = open_rows(path, decode_once=True)
            except ImageError as exc:
                raise ImageError(f"passes[{p.index}].{which}: {exc}") from exc
            if img.shape != self.shape:
                raise ImageMismatchError(
                    f"passes[{p.index}].{which} {path.name} is {img.shape[1]} × {img.shape[0]} px "
                    f"with {img.shape[2]} channel(s), but the session is {session.width} × "
                    f"{session.height} px with {session.channels}; the file changed since loading")
            images[which] = img
        self._raw, self._white, self._dark = images["file"], images.get("white"), images.get("dark")
        self._raw_level = self._clip_level(self._raw)
        self._white_level = None if self._white is None else self._clip_level(self._white)
        self._scale = np.float32(session.white_reflectance * p.light.direction[2])

    @property
    def shape(self) -> tuple[int, int, int]:
        """(height, width, channels) of the pass's files, pixels (height and width swapped for a
        pass turned by 90° or 270° on a non-square session)."""
        if self.pass_.rotation in (90, 270) and self._turned:
            return self.session.width, self.session.height, self.session.channels
        return self.session.height, self.session.width, self.session.channels

    def _clip_level(self, img: ImageRows):
        """Saturation level in the file's own units (a code for integer files), or None."""
        sat = self.pass_.saturation
        if img.max_code is not None:
            code = img.max_code if sat is None else math.ceil(min(sat, 1.0) * img.max_code - 1e-6)
            return img.dtype.type(code)
        return None if sat is None else np.float32(sat)

    def _linear(self, img: ImageRows, band: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Linear values × ``scale`` of ``band`` (rows of ``img`` as stored), float32 (a linear
        integer file: one multiply, 3× faster than the table)."""
        if img.max_code is None:
            return band * np.float32(scale) if scale != 1.0 else band
        if self.session.transfer == "linear":
            out = band.astype(np.float32)
            out *= np.float32(scale / img.max_code)
            return out
        out = _lut(img.max_code, self.session.transfer)[band]
        if scale != 1.0:
            out *= np.float32(scale)
        return out

    @staticmethod
    def _clipped(band: np.ndarray, level) -> np.ndarray | None:
        if level is None:
            return None
        out = band[..., 0] >= level
        for c in range(1, band.shape[2]):   # channel by channel: 2.5× faster than any(axis=2)
            out |= band[..., c] >= level
        return out

    def read(self, rows: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated values and clip flags of the rows ``rows`` (a slice of image rows).

        Returns
        -------
        values : (h, W, C) float32, in the pixel units of docs/conventions.md (ρ·n·s). Not clamped:
            noise can make them slightly negative. At clipped pixels they are finite (0 where the
            white reference is not above the dark) but meaningless.
        clipped : (h, W) bool, True where the pixel must not be used.
        """
        if not isinstance(rows, slice):
            raise TypeError(f"rows must be a slice of image rows, not {type(rows).__name__}")
        fh, fw, _ = self.shape
        start, stop, step = rows.indices(fh)
        band = max(1, _BAND_PIXELS // fw)
        if step != 1 or stop - start <= band:
            return self._read(rows)
        # Large reads go band by band into the output: temporaries stay in cache (≈3× faster).
        values = np.empty((stop - start, fw, self.session.channels), np.float32)
        clipped = np.empty((stop - start, fw), bool)
        for a in range(start, stop, band):
            b = min(a + band, stop)
            values[a - start:b - start], clipped[a - start:b - start] = self._read(slice(a, b))
        return values, clipped

    def _read(self, rows: slice) -> tuple[np.ndarray, np.ndarray]:
        raw_band = self._raw[rows]
        clipped = self._clipped(raw_band, self._raw_level)
        if self._white is None and self._dark is None:   # v = raw / intensity in one pass
            scale = 1.0 / self.pass_.light.intensity
            if self._raw.max_code is None:   # a float file: always a new array, never the reader's own
                values = np.multiply(raw_band, np.float32(scale), dtype=np.float32)
            else:
                values = self._linear(self._raw, raw_band, scale)
            return values, np.zeros(values.shape[:2], dtype=bool) if clipped is None else clipped
        raw = self._linear(self._raw, raw_band)
        if clipped is None:
            clipped = np.zeros(raw.shape[:2], dtype=bool)
        dark = None if self._dark is None else self._linear(self._dark, self._dark[rows])
        signal = raw if dark is None else raw - dark
        if self._white is None:
            return (signal / np.float32(self.pass_.light.intensity)).astype(np.float32, copy=False), clipped
        white_band = self._white[rows]
        white = self._linear(self._white, white_band)
        span = white if dark is None else white - dark
        good = span > 0
        values = np.divide(signal, span, out=np.zeros(signal.shape, np.float32), where=good)
        values *= self._scale
        clipped |= ~good.all(axis=2)
        white_clipped = self._clipped(white_band, self._white_level)
        if white_clipped is not None:
            clipped |= white_clipped
        return values, clipped


def open_pass(session: Session, p: Pass) -> PassReader:
    """Open the files of pass ``p`` and return a reader of calibrated row bands.

    Raises ImageError (unreadable file, non-finite values) or ImageMismatchError (a file no
    longer matches the session's size).
    """
    return PassReader(session, p)


# --------------------------------------------------------------------------- summary
def one_line_each(lines: list[str]) -> str:
    """``lines`` joined by line breaks, each made :func:`one_line` (names in a session may hold any text)."""
    return "\n".join(one_line(line) for line in lines)


def describe_session(session: Session) -> str:
    """Human-readable summary: resolution, size in pixels and millimetres, passes and files."""
    rel = lambda path: path.relative_to(session.root).as_posix() if path else "-"  # noqa: E731
    pitch = session.pixel_pitch_mm
    doc = session.document
    lines = [
        f"GlossScan session {session.root}",
        f"  {session.dpi:g} dpi ({pitch:.4f} mm per pixel); {session.width} × {session.height} px "
        f"= {session.width * pitch:.1f} × {session.height * pitch:.1f} mm (width × height); "
        f"{session.channels} channel(s)",
        f"  transfer {session.transfer}; white reflectance {session.white_reflectance:g}"
        + (f"; session dark {doc['dark']}" if "dark" in doc else ""),
    ]
    if "created" in doc:
        lines.append(f"  created {doc['created']}")
    if isinstance(doc.get("device"), dict) and doc["device"]:
        lines.append("  device " + ", ".join(f"{k}={v}" for k, v in doc["device"].items()))
    lines.append(f"  {len(session.passes)} pass(es): {len(session.diffuse_passes)} diffuse, "
                 f"{len(session.specular_passes)} specular  (azimuth from +x toward +y, up the image)")
    for p in session.passes:
        s = p.light.direction
        name = f" {p.light.name!r}" if p.light.name else ""
        lines.append(
            f"  [{p.index}] {p.role:<8} {rel(p.file)}{name}: s = ({s[0]:+.4f}, {s[1]:+.4f}, {s[2]:+.4f}),"
            f" elevation {p.light.elevation_deg:.1f}°, azimuth {p.light.azimuth_deg:.1f}°;"
            f" white {rel(p.white)}, dark {rel(p.dark)}"
            + (f", intensity {p.light.intensity:g}" if p.light.intensity != 1 else "")
            + (f", rotation {p.rotation}°" if p.rotation else "")
            + (f", saturation {p.saturation:g}" if p.saturation is not None else ""))
        if p.registration:
            r = p.registration
            lines.append(f"      registered to {r['reference']}: shift ({r['shift_row_px']:+.3f}, {r['shift_col_px']:+.3f}) px "
                         f"(row, col), {r['angle_deg']:+.4f}°, scale {r['scale_row']:.5f} × {r['scale_col']:.5f}"
                         + (f", on {r['method']} features" if "method" in r else ""))
    registration = doc.get("metadata", {}).get("registration")   # written by acquisition; free data
    unregistered = registration.get("unregistered") if isinstance(registration, dict) else None
    if isinstance(unregistered, dict):
        lines.extend(f"  {show(name, 80)[1:-1]}: {show(why, 200)[1:-1]}" for name, why in unregistered.items())
    return one_line_each(lines)
