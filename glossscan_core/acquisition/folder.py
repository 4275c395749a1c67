"""Folder import: scans made with any scanning software, one file per pass, into a session.

The passes are described either by a **sidecar** JSON file — the session.json format v1
(``glossscan_core/schemas/session-v1.schema.json``) whose paths are relative to the sidecar's
folder, ``format``/``version`` optional — or by a **name pattern** such as
``"scan_e{elevation}_a{azimuth}_{kind}.tif"`` with the fields

- ``{elevation}``, ``{azimuth}``: the light, degrees (docs/conventions.md: azimuth from +x toward +y;
  the −y side is −90); both needed unless given once for all files;
- ``{role}``: ``diffuse`` or ``specular`` (default diffuse);
- ``{kind}``: ``sheet`` (default), ``white`` or ``dark``; a white/dark file belongs to the
  sheet pass with the same light; a dark file with no light fields is the session's dark.

Every file must have the same size, channel count, bit depth and dpi (read from the PNG pHYs
chunk or the TIFF resolution tags; ``dpi`` must be given where the files carry none), or the
import is refused with a message naming the odd file. Each file is copied byte for byte into
the session folder (temporary file, fsync, rename), its SHA-256 checked against the source and
recorded in the journal and in session.json's metadata. The source files are never changed.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import struct
import tempfile
from pathlib import Path

import numpy as np
import tifffile

from ..errors import FolderImportError, GlossScanError, one_line, printable
from ..geometry import direction_from_angles
from ..imageio import SUPPORTED_EXTENSIONS, atomic_write_bytes, read_image
from ..session import SESSION_FILE, session_document, write_session
from .journal import JOURNAL_FILE, PLAN_FILE, Journal, sha256_file
from .runner import session_folder, session_lock, write_registered_session

__all__ = ["import_folder", "file_dpi", "match_pattern"]

_FIELDS = {"elevation": r"(?P<elevation>[-+]?\d+(?:\.\d+)?)", "azimuth": r"(?P<azimuth>[-+]?\d+(?:\.\d+)?)",
           "role": r"(?P<role>diffuse|specular)", "kind": r"(?P<kind>sheet|white|dark)"}


def file_dpi(path) -> float | None:
    """Resolution a PNG (pHYs, metre unit) or TIFF (XResolution) file records, dpi; None if none."""
    p = Path(path)
    if p.suffix.lower() == ".png":
        data = p.read_bytes()
        pos = 8
        while pos + 8 <= len(data):
            length, kind = struct.unpack(">I4s", data[pos:pos + 8])
            if kind == b"pHYs" and length == 9:
                x, y, unit = struct.unpack(">IIB", data[pos + 8:pos + 17])
                return round(x * 0.0254, 1) if unit == 1 and x == y else None  # integer px/m: 0.1 dpi
            if kind in (b"IDAT", b"IEND"):
                return None
            pos += 12 + length
        return None
    if p.suffix.lower() in (".tif", ".tiff"):
        with tifffile.TiffFile(p) as tif:
            tags = tif.pages[0].tags
            if "XResolution" not in tags:
                return None
            num, den = tags["XResolution"].value
            unit = tags["ResolutionUnit"].value if "ResolutionUnit" in tags else 2
            dpi = num / den * (2.54 if int(unit) == 3 else 1.0)
            return round(dpi, 3) if int(unit) in (2, 3) else None
    return None


def match_pattern(folder, pattern: str, elevation: float | None = None, azimuth: float | None = None) -> dict:
    """A sidecar-like description ({"passes": [...], "dark"?}) from the files whose names match ``pattern``."""
    folder = Path(folder)
    regex, pos = "", 0
    for m in re.finditer(r"\{(\w+)\}", pattern):
        if m.group(1) not in _FIELDS:
            raise FolderImportError(f"name pattern {pattern!r}: unknown field {{{m.group(1)}}}; use "
                                    + ", ".join("{" + f + "}" for f in _FIELDS))
        regex += re.escape(pattern[pos:m.start()]) + _FIELDS[m.group(1)]
        pos = m.end()
    regex = re.compile(regex + re.escape(pattern[pos:]) + r"\Z", re.IGNORECASE)
    lights: dict = {}
    dark = None
    for path in sorted(folder.iterdir()):
        m = regex.match(path.name)
        if not m or not path.is_file():
            continue
        g = m.groupdict()
        kind = (g.get("kind") or "sheet").lower()
        e = float(g["elevation"]) if g.get("elevation") is not None else elevation
        a = float(g["azimuth"]) if g.get("azimuth") is not None else azimuth
        if kind == "dark" and g.get("elevation") is None and g.get("azimuth") is None:
            dark = path.name
            continue
        if e is None or a is None:
            raise FolderImportError(f"{path.name}: the name pattern gives no {'elevation' if e is None else 'azimuth'}; "
                                    "add the field to the pattern or give --elevation/--azimuth")
        key = (e, a, (g.get("role") or "diffuse").lower())
        entry = lights.setdefault(key, {})
        if kind in entry:
            raise FolderImportError(f"{path.name} and {entry[kind]} are both the {kind} file of the light at "
                                    f"elevation {e:g}°, azimuth {a:g}°; keep one")
        entry[kind] = path.name
    passes = []
    for (e, a, role), entry in lights.items():
        if "sheet" not in entry:
            raise FolderImportError(f"{', '.join(entry.values())}: a {'/'.join(entry)} file for the light at "
                                    f"elevation {e:g}°, azimuth {a:g}° but no sheet scan under it")
        d = direction_from_angles(e, a)
        p = {"file": entry["sheet"], "role": role,
             "light": {"direction": [round(float(c), 9) for c in d], "name": f"elevation {e:g}° azimuth {a:g}°"}}
        p.update({k: entry[k] for k in ("white", "dark") if k in entry})
        passes.append(p)
    if not passes:
        raise FolderImportError(f"no file in {folder} matches the name pattern {pattern!r}")
    return {"passes": passes, **({"dark": dark} if dark else {})}


def import_folder(source, dest, sidecar=None, pattern: str | None = None, dpi: float | None = None,
                  elevation: float | None = None, azimuth: float | None = None,
                  white_reflectance: float | None = None) -> Path:
    """Import the scans in ``source`` into a new session folder ``dest``; returns ``dest``.

    Give ``sidecar`` (a JSON file) or ``pattern`` (see the module docstring). Holds the session's
    lock (:func:`.runner.session_lock`) while it writes ``dest``. Raises
    FolderImportError where files disagree in size, channels, bit depth or dpi, or where the
    description names a file that is missing or of an unsupported type.
    """
    if (sidecar is None) == (pattern is None):
        raise FolderImportError("give exactly one of a sidecar file (--sidecar) or a name pattern (--pattern)")
    if not Path(source).is_dir():
        raise FolderImportError(f"{printable(source)} is not a folder of scans; give the folder that holds them")
    source, dest = Path(source), session_folder(dest, must_exist=False)
    if sidecar is not None:
        try:
            desc = json.loads(Path(sidecar).read_bytes())
        except (OSError, ValueError, RecursionError) as exc:
            raise FolderImportError(f"cannot read the sidecar {printable(sidecar)}: "
                                    f"{getattr(exc, 'strerror', None) or exc}") from exc
        if not isinstance(desc, dict) or not isinstance(desc.get("passes"), list) or not desc["passes"] \
                or not all(isinstance(p, dict) and isinstance(p.get("file"), str) for p in desc["passes"]):
            raise FolderImportError(f"{printable(sidecar)}: the sidecar needs a \"passes\" list of objects with a "
                                    "\"file\" each, in the session.json format "
                                    "(glossscan_core/schemas/session-v1.schema.json)")
        base = Path(sidecar).parent
    else:
        desc = match_pattern(source, pattern, elevation, azimuth)
        base = source
    with session_lock(dest):
        if dest.exists() and any(dest.iterdir()):
            raise FolderImportError(f"{printable(dest)} exists and is not empty; choose a new session folder")
        return _import(source, dest, desc, base, dpi, white_reflectance)


def _import(source: Path, dest: Path, desc: dict, base: Path, dpi, white_reflectance) -> Path:
    """Check everything (files, sizes, dpi, the session document), then copy and write ``dest``;
    a failure while writing leaves ``dest`` as empty as it was."""
    files = []  # relative names in the order they appear
    for i, p in enumerate([desc, *desc["passes"]]):
        for field in ("file", "white", "dark") if i else ("dark",):
            if field in p and not isinstance(p[field], str):
                where = f"passes[{i - 1}].{field}" if i else field
                raise FolderImportError(f"the description's {where} is {p[field]!r}; give a file name (a string)")
            if isinstance(p.get(field), str) and p[field] not in files:
                files.append(p[field])
    rename = {rel: Path(rel).name for rel in files}
    reserved = (SESSION_FILE, JOURNAL_FILE, PLAN_FILE)
    if len(set(rename.values())) != len(rename) or any(n in reserved for n in rename.values()):
        raise FolderImportError("two files to import share a name in different sub-folders (or one is called "
                                f"{SESSION_FILE}, {JOURNAL_FILE} or {PLAN_FILE}); give them distinct names")
    facts = {}
    for rel in files:
        path = base / rel
        if not rel or not rel.isprintable() or len(os.fsencode(Path(rel).name)) > 200:
            raise FolderImportError(f"{printable(rel)}: a file name to import must be printable and at most 200 "
                                    "bytes long; rename the file")
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise FolderImportError(f"{rel}: give file names relative to the sidecar's folder, without '..'")
        if not path.is_file():
            raise FolderImportError(f"{path} is named in the description but is not a file there")
        if path.suffix.lower() not in SUPPORTED_EXTENSIONS:
            raise FolderImportError(f"{path.name}: unsupported file type; export the scans as 16-bit PNG or TIFF")
        if not os.access(path, os.R_OK):
            raise FolderImportError(f"{path} cannot be read (permission denied); make it readable and import again")
        try:
            img = read_image(path)
            found_dpi = file_dpi(path)
            digest = sha256_file(path)
        except (GlossScanError, OSError, ValueError) as exc:
            raise FolderImportError(f"{path.name} cannot be read: "
                                    f"{one_line(getattr(exc, 'strerror', None) or exc)}") from exc
        bits = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(img.array.dtype, 32)
        facts[rel] = (img.shape, bits, found_dpi, digest)
    ref = files[0] if not desc["passes"] else desc["passes"][0]["file"]
    (rh, rw, rc), rbits, _, _ = facts[ref]
    dpis = {rel: f[2] for rel, f in facts.items() if f[2] is not None}
    for rel, ((h, w, c), bits, _, _) in facts.items():
        if (h, w) != (rh, rw):
            raise FolderImportError(f"{rel} is {w} × {h} px but {ref} is {rw} × {rh} px; every pass must be "
                                    "scanned with the same area and resolution (rescan or crop alike)")
        if c != rc:
            raise FolderImportError(f"{rel} has {c} channel(s) but {ref} has {rc}; scan every pass in the same "
                                    "colour mode")
        if bits != rbits:
            raise FolderImportError(f"{rel} is {bits}-bit but {ref} is {rbits}-bit; scan every pass at the same "
                                    "bit depth (16-bit preferred)")
    given = dpi if dpi is not None else desc.get("dpi")
    if given is not None:
        if isinstance(given, bool) or not isinstance(given, (int, float)) or not 1e-3 <= given <= 1e6:
            raise FolderImportError(f"the dpi {given!r} must be a number in 0.001..1e6")
        for rel, d in dpis.items():
            if abs(d - float(given)) > 0.5:
                raise FolderImportError(f"{rel} records {d:g} dpi but the session is {float(given):g} dpi; "
                                        "the resolution must agree (rescan, or fix the dpi you gave)")
    elif dpis:
        first_rel, first = next(iter(dpis.items()))
        for rel, d in dpis.items():
            if abs(d - first) > 0.5:
                raise FolderImportError(f"{rel} records {d:g} dpi but {first_rel} records {first:g} dpi; every "
                                        "pass must be scanned at the same resolution")
        given = first
    else:
        raise FolderImportError("the files record no resolution; give the dpi (--dpi, or \"dpi\" in the sidecar)")
    doc = _document(source, desc, rename, float(given), rbits, {rename[rel]: f[3] for rel, f in facts.items()},
                    white_reflectance)
    with tempfile.TemporaryDirectory(prefix=".glossscan-import-") as scratch:
        try:
            write_session(scratch, doc)   # the document must be one session.json takes, before any copy
        except GlossScanError as exc:
            why = str(exc).replace(str(Path(scratch) / SESSION_FILE), SESSION_FILE)
            raise FolderImportError(f"the description does not make a valid session: {one_line(why)}") from exc
    made = not dest.exists()
    try:
        _copy_and_write(dest, source, base, files, facts, float(given), doc)
    except BaseException:
        # nothing of a failed import stays behind (the folder was empty, and the lock is held)
        if made:
            shutil.rmtree(dest, ignore_errors=True)
        elif dest.is_dir():
            for entry in dest.iterdir():
                shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink(missing_ok=True)
        raise
    return dest


def _document(source: Path, desc: dict, rename: dict, dpi: float, bits: int, checksums: dict,
              white_reflectance) -> dict:
    """The session.json document of an import, its files renamed into the session folder."""
    passes = []
    for p in desc["passes"]:
        q = dict(p)
        for field in ("file", "white", "dark"):
            if field in q:
                q[field] = rename[q[field]]
        passes.append(q)
    doc = session_document(dpi, device={"backend": "folder", "source": str(source.resolve()), "bit_depth": bits},
                           passes=passes, metadata={"journal": JOURNAL_FILE, "checksums": checksums,
                                                    **({"import": desc["metadata"]} if isinstance(desc.get("metadata"), dict) else {})})
    for key in ("transfer", "white_reflectance", "created"):
        if key in desc:
            doc[key] = desc[key]
    if white_reflectance is not None:
        doc["white_reflectance"] = float(white_reflectance)
    if "dark" in desc:
        doc["dark"] = rename[desc["dark"]]
    return doc


def _copy_and_write(dest: Path, source: Path, base: Path, files: list, facts: dict, dpi: float, doc: dict) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    journal = Journal(dest)
    journal.append("begin", plan=None, backend={"backend": "folder", "source": str(source.resolve())},
                   steps=len(files))
    for i, rel in enumerate(files):
        src = base / rel
        data = src.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        target = dest / Path(rel).name
        if digest != facts[rel][3]:
            raise FolderImportError(f"{rel} changed while importing; import again once it is written")
        atomic_write_bytes(target, data)
        if sha256_file(target) != digest:
            raise FolderImportError(f"{rel}: the copy in {dest} does not match the source (the disk is failing?); "
                                    "import again")
        journal.append("pass", step=i, kind="import", file=target.name, source=str(src), sha256=digest,
                       bytes=len(data), shape=list(facts[rel][0]), bit_depth=facts[rel][1], dpi=dpi, metadata={})
    try:
        write_registered_session(dest, doc, journal)
    except GlossScanError as exc:
        raise FolderImportError(f"the imported session does not load: {one_line(exc)}") from exc
    journal.append("complete", session=SESSION_FILE)
