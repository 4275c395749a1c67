"""SANE scanners: any scanner SANE supports, 16-bit colour, options read from the device.

Two engines:

- ``scanimage`` (sane-utils) as a subprocess: a hung scanner cannot take the caller (Blender)
  down with it; progress comes from the bytes read, cancel is SIGINT (scanimage then calls
  ``sane_cancel``), and a scanner that sends nothing for ``stall_timeout_s`` is killed.
- python-sane's ``arr_scan()`` where the binding is importable (its ``scan()``/``snap()`` are
  broken at 16 bit). It reads the whole image in one call (no line progress); cancel is
  ``sane_cancel`` from a watcher thread (the SANE standard allows it while a read is in progress,
  and ``arr_snap`` releases the GIL around each ``sane_read``), which ends the read.

``engine="auto"`` uses python-sane when importable, else scanimage. Options always come from
the device itself: ``scanimage -A`` is parsed into :class:`Capabilities` (modes, bit depths,
resolutions, the scan area, and the genesys family's ``--lamp-off-scan``, used when an external
lamp lights the sheet). ``config_dir`` sets ``SANE_CONFIG_DIR`` (a folder whose ``dll.conf``
lists the backends, e.g. ``glossscan_core/acquisition/sane-config`` with SANE's ``test``).

SANE errors become :class:`~glossscan_core.errors.ScannerError` with the SANE status and what
to do (cover open: close the lid; jammed: clear the feeder; I/O error: check the cable).
"""

from __future__ import annotations

import os
import re
import selectors
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np

from ..errors import ScanCancelledError, ScannerError
from .base import Backend, Capabilities, DeviceInfo, Light, ScanProgress, ScanResult, ScanSettings, check_cancel

__all__ = ["SaneBackend", "parse_options", "SANE_STATUS", "TEST_CONFIG_DIR"]

#: A SANE config folder inside the repository whose dll.conf lists only SANE's ``test`` backend.
TEST_CONFIG_DIR = Path(__file__).with_name("sane-config")

#: SANE_Status codes (scanimage's exit status is the status of the failing call) -> (name, advice).
SANE_STATUS = {
    1: ("SANE_STATUS_UNSUPPORTED", "the scanner does not support this operation; check the scan settings"),
    2: ("SANE_STATUS_CANCELLED", "the scan was cancelled"),
    3: ("SANE_STATUS_DEVICE_BUSY", "the scanner is busy (another program uses it); close it and retry"),
    4: ("SANE_STATUS_INVAL", "the scanner refused a setting; see `glossscan scan devices --capabilities`"),
    5: ("SANE_STATUS_EOF", "the scanner ended the data early; retry the scan"),
    6: ("SANE_STATUS_JAMMED", "the document feeder is jammed; clear it and resume the session"),
    7: ("SANE_STATUS_NO_DOCS", "the document feeder is empty; load the sheet and resume"),
    8: ("SANE_STATUS_COVER_OPEN", "the scanner cover is open; close the lid and resume the session"),
    9: ("SANE_STATUS_IO_ERROR", "input/output error talking to the scanner; check its cable and power, then resume"),
    10: ("SANE_STATUS_NO_MEM", "the scanner driver ran out of memory; scan a smaller area or lower dpi"),
    11: ("SANE_STATUS_ACCESS_DENIED", "access to the scanner was denied; check permissions (the 'scanner' group)"),
}

_OPTION = re.compile(r"^ {4}(?P<name>--?[A-Za-z0-9][\w-]*)(?:\[=\((?P<bool>[^)]*)\)\])?"
                     r"(?: (?P<spec>.*?))?(?: \[(?P<default>[^\]]*)\])?\s*$")
_RANGE = re.compile(r"^(?P<lo>-?\d+(?:\.\d+)?)\.\.(?P<hi>-?\d+(?:\.\d+)?)(?P<unit>[a-zA-Z%]*)"
                    r"(?:,\.\.\.)?(?: \(in steps of (?P<step>-?\d+(?:\.\d+)?)\))?$")
_UNITS = ("dpi", "mm", "bit", "pel", "%", "us")
_SHORT = {"-l": "tl-x", "-t": "tl-y", "-x": "width", "-y": "height"}


def parse_options(text: str) -> dict:
    """Options of ``scanimage -A``: name -> {"kind", "values" | "range", "unit", "default", "active"}.

    kind is "bool", "range" ((lo, hi, step) floats), "list" (the allowed values, numbers as
    floats where every value is a number) or "other". Geometry options keep their short names
    (-l, -t, -x, -y). Inactive options are listed with active False.
    """
    out = {}
    for line in text.splitlines():
        m = _OPTION.match(line)
        if not m:
            continue
        name, spec, default = m.group("name"), (m.group("spec") or "").strip(), m.group("default")
        if default is None and spec.startswith("[") and spec.endswith("]"):  # "--flag[=(yes|no)] [no]"
            spec, default = "", spec[1:-1]
        opt = {"default": default, "active": default != "inactive", "unit": ""}
        if m.group("bool") is not None:
            opt.update(kind="bool", values=tuple(m.group("bool").split("|")))
        elif (r := _RANGE.match(spec)) is not None:
            opt.update(kind="range", range=(float(r["lo"]), float(r["hi"]), float(r["step"] or 0)), unit=r["unit"])
        elif "|" in spec:
            values = spec.split("|")
            unit = next((u for u in _UNITS if values[-1].endswith(u)), "")
            if unit:
                values[-1] = values[-1][: -len(unit)]
            try:
                values = [float(v) for v in values]
            except ValueError:
                pass
            opt.update(kind="list", values=tuple(values), unit=unit)
        else:
            opt.update(kind="other", spec=spec)
        out[name.lstrip("-") if name.startswith("--") else name] = opt
    return out


def _python_sane():
    try:
        import sane  # python-sane
        return sane
    except ImportError:
        return None


class SaneBackend(Backend):
    """Scanners through SANE. See the module docstring for the engines.

    device : SANE device name (``scanimage -L``); "" takes the first device found.
    engine : "auto", "scanimage" or "python-sane".
    config_dir : SANE_CONFIG_DIR for the scanimage subprocess and python-sane (None: as set).
    stall_timeout_s : seconds without data after which a scanimage scan is killed (hung scanner).
    """

    name = "sane"
    physical = True

    def __init__(self, device: str = "", engine: str = "auto", config_dir=None, scanimage: str = "scanimage",
                 stall_timeout_s: float = 60.0):
        if engine not in ("auto", "scanimage", "python-sane"):
            raise ScannerError(f"unknown SANE engine {engine!r}; choose auto, scanimage or python-sane")
        if engine == "auto":
            engine = "python-sane" if _python_sane() is not None else "scanimage"
        if engine == "python-sane" and _python_sane() is None:
            raise ScannerError("python-sane is not installed (pip install python-sane, which needs libsane-dev "
                               "and a C compiler); or use engine='scanimage'")
        self.device, self.engine, self.scanimage = device, engine, scanimage
        self.config_dir = None if config_dir is None else str(config_dir)
        self.stall_timeout_s = float(stall_timeout_s)
        self._caps: dict = {}

    def config(self) -> dict:
        return {"backend": self.name, "device": self.device, "engine": self.engine,
                **({"config_dir": self.config_dir} if self.config_dir else {}), "stall_timeout_s": self.stall_timeout_s}

    # ---------------------------------------------------------------- scanimage helpers
    def _env(self) -> dict:
        env = dict(os.environ)
        if self.config_dir:
            env["SANE_CONFIG_DIR"] = self.config_dir
        return env

    def _run(self, args, timeout=60.0) -> str:
        exe = shutil.which(self.scanimage)
        if exe is None:
            raise ScannerError(f"the program {self.scanimage!r} was not found; install SANE's sane-utils "
                               "(Debian: apt-get install sane-utils libsane1; `make setup` does it)")
        try:
            res = subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout, env=self._env())
        except subprocess.TimeoutExpired as exc:
            raise ScannerError(f"`scanimage {' '.join(args)}` did not answer within {timeout:g} s; the scanner "
                               "or its driver hangs: unplug and replug it") from exc
        if res.returncode != 0:
            raise _status_error(res.returncode, res.stderr, f"scanimage {' '.join(args)}")
        return res.stdout

    def _device(self, device: str = "") -> str:
        device = device or self.device
        if device:
            return device
        found = self.devices()
        if not found:
            raise ScannerError("SANE finds no scanner; check that it is plugged in and switched on, that "
                               "`scanimage -L` lists it, and that its backend is in dll.conf")
        self.device = found[0].name
        return self.device

    def devices(self) -> list[DeviceInfo]:
        out = self._run(["-f", "%d\t%v\t%m\t%t%n"], timeout=120.0)
        return [DeviceInfo(*(line.split("\t") + ["", "", ""])[:4]) for line in out.splitlines() if line.strip()]

    def options(self, device: str = "") -> dict:
        """The device's options as :func:`parse_options` reads them from ``scanimage -A``."""
        device = self._device(device)
        if device not in self._caps:
            self._caps[device] = parse_options(self._run(["-d", device, "-A"]))
        return self._caps[device]

    def capabilities(self, device: str = "") -> Capabilities:
        opts = self.options(device)
        res = opts.get("resolution", {})
        depth = opts.get("depth", {"kind": "list", "values": (8.0,)})
        depths = tuple(int(v) for v in depth.get("values", ()) if v in (8.0, 16.0)) if depth["kind"] == "list" \
            else tuple(d for d in (8, 16) if depth.get("range", (0, 0))[0] <= d <= depth.get("range", (0, 0))[1])
        modes = tuple(str(v) for v in opts.get("mode", {}).get("values", ()))
        width = opts.get("-x", {}).get("range", (0, 0, 0))[1]
        height = opts.get("-y", {}).get("range", (0, 0, 0))[1]
        lamp = opts.get("lamp-off-scan")
        return Capabilities(tuple(res["values"]) if res.get("kind") == "list" else None,
                            res.get("range") if res.get("kind") == "range" else None,
                            depths, modes, (width, height), bool(lamp and lamp["kind"] == "bool"), opts)

    # ---------------------------------------------------------------- options for a scan
    def _settings_args(self, settings: ScanSettings, device: str) -> list[tuple[str, str]]:
        """[(option, value)] for the settings, each checked against what the device offers."""
        opts = self.options(device)
        caps = self.capabilities(device)
        want = "color" if settings.colour else "gray"
        mode = next((m for m in caps.modes if m.casefold() == want or (want == "gray" and m.casefold() == "grey")), None)
        if mode is None:
            raise ScannerError(f"{device} offers the modes {', '.join(caps.modes) or 'none'}, not {want}; "
                               "choose another scanner or mode")
        if settings.bit_depth not in caps.bit_depths:
            raise ScannerError(f"{device} scans {', '.join(map(str, caps.bit_depths))} bit, not {settings.bit_depth}")
        if not caps.supports_dpi(settings.dpi):
            raise ScannerError(f"{device} cannot scan at {settings.dpi:g} dpi; it offers {caps.describe_dpi()}")
        args = [("mode", mode), ("depth", str(settings.bit_depth)), ("resolution", f"{settings.dpi:g}")]
        if settings.area_mm is not None:
            for short, value in zip(("-l", "-t", "-x", "-y"), settings.area_mm):
                o = opts.get(short)
                if o is None or o["kind"] != "range":
                    raise ScannerError(f"{device} has no scan area option {short}; scan the whole platen (no --area)")
                lo, hi, _ = o["range"]
                if not lo - 1e-6 <= value <= hi + 1e-6:
                    raise ScannerError(f"scan area {short} {value:g} mm lies outside {lo:g}..{hi:g} mm of {device}")
                args.append((short, f"{value:g}"))
        lamp = opts.get("lamp-off-scan")
        if settings.lamp_off:
            if lamp is None or not lamp["active"]:
                raise ScannerError(f"{device} has no active --lamp-off-scan option, so its own lamp cannot be off "
                                   "for external-lamp passes and dark frames; use a SANE genesys scanner")
            args.append(("lamp-off-scan", "yes"))
        elif lamp is not None and lamp["active"]:
            args.append(("lamp-off-scan", "no"))
        for name, value in settings.extra.items():
            o = opts.get(name)
            if o is None:
                raise ScannerError(f"{device} has no option --{name}; see `scanimage -d {device} -A`")
            if isinstance(value, bool):
                value = "yes" if value else "no"
            args.append((name, str(value)))
        return args

    # ---------------------------------------------------------------- scanning
    def scan(self, settings: ScanSettings, light: Light, target: str = "sheet",
             progress: ScanProgress | None = None, cancel: threading.Event | None = None,
             label: str = "") -> ScanResult:
        device = self._device(settings.device)
        args = self._settings_args(settings, device)
        check_cancel(cancel)
        t0 = time.monotonic()
        if self.engine == "python-sane":
            image = self._scan_python_sane(device, args, progress, cancel)
        else:
            image = self._scan_scanimage(device, args, progress, cancel)
        if image.shape[2] == 1 and settings.colour:
            raise ScannerError(f"{device} returned a grey image for a colour scan")
        meta = {"backend": self.name, "engine": self.engine, "device": device, "options": dict(args),
                "seconds": round(time.monotonic() - t0, 3)}
        return ScanResult(image, float(settings.dpi), meta)

    def _scan_scanimage(self, device, args, progress, cancel) -> np.ndarray:
        exe = shutil.which(self.scanimage)
        if exe is None:
            raise ScannerError(f"the program {self.scanimage!r} was not found; install sane-utils")
        cmd = [exe, "-d", device, "--format=pnm"]
        for name, value in args:
            cmd += [name, value] if name in _SHORT else [f"--{name}={value}"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=self._env(),
                                start_new_session=True)  # its own group: a terminal's Ctrl-C goes through us
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ, "out")
        sel.register(proc.stderr, selectors.EVENT_READ, "err")
        out, err = bytearray(), bytearray()
        header = None
        last_data = time.monotonic()
        cancelled = False
        reported = None  # when scanimage printed a sane_start/sane_read error
        try:
            while sel.get_map():
                if cancel is not None and cancel.is_set() and not cancelled:
                    proc.send_signal(signal.SIGINT)  # scanimage calls sane_cancel and exits
                    cancelled = True
                    cancel_time = time.monotonic()
                if cancelled and time.monotonic() - cancel_time > 10:
                    os.killpg(proc.pid, signal.SIGKILL)
                for key, _ in sel.select(timeout=0.1):
                    chunk = os.read(key.fileobj.fileno(), 1 << 16)
                    if not chunk:
                        sel.unregister(key.fileobj)
                        continue
                    if key.data == "err":
                        err += chunk
                        if reported is None and _REPORTED.search(err.decode("utf-8", "replace")):
                            reported = time.monotonic()
                        continue
                    out += chunk
                    last_data = time.monotonic()
                    if header is None:
                        header = _pnm_header(out)
                    if header is not None and progress is not None:
                        w, h, c, maxval, start = header
                        row = w * c * (2 if maxval > 255 else 1)
                        progress(min(h, (len(out) - start) // row), h)
                if reported is not None and proc.poll() is None and time.monotonic() - reported > REPORTED_GRACE_S:
                    # scanimage has said why it stopped but sometimes hangs in its SIGPIPE handler
                    # (measured: 1 run in 10 with the test device's injected cover-open error)
                    os.killpg(proc.pid, signal.SIGKILL)
                if not cancelled and time.monotonic() - last_data > self.stall_timeout_s:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    raise ScannerError(f"{device} sent no data for {self.stall_timeout_s:g} s; the scan was stopped. "
                                       "Check the scanner (power, cable, lid), then resume the session")
            rc = proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            sel.close()
            proc.stdout.close()
            proc.stderr.close()
        if cancelled:
            raise ScanCancelledError("the scan was cancelled (the scanner was told to stop); finished passes are "
                                     "kept, run `glossscan scan resume FOLDER` to go on")
        if rc != 0:
            raise _status_error(rc, err.decode("utf-8", "replace"), f"scanning with {device}")
        if header is None:
            raise ScannerError(f"{device} returned no image (scanimage wrote {len(out)} bytes without a PNM header)")
        w, h, c, maxval, start = header
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        need = w * h * c * dtype.itemsize
        if len(out) - start < need:
            raise ScannerError(f"{device} sent {len(out) - start} of {need} bytes of a {w} × {h} px image; the scan "
                               "was cut short. Check the scanner, then resume the session")
        image = np.frombuffer(bytes(out[start:start + need]), dtype).reshape(h, w, c)
        return image.astype(np.uint16 if maxval > 255 else np.uint8)

    def _scan_python_sane(self, device, args, progress, cancel=None) -> np.ndarray:
        sane = _python_sane()
        if self.config_dir:
            os.environ["SANE_CONFIG_DIR"] = self.config_dir  # read by sane_init below
        _sane_init(sane)
        try:
            dev = sane.open(device)
        except Exception as exc:
            raise ScannerError(f"SANE cannot open {device}: {exc}") from exc
        try:
            names = {"-l": "tl_x", "-t": "tl_y"}
            area = dict(args)
            for name, value in args:
                if name in ("-x", "-y"):
                    continue
                attr = names.get(name, name.replace("-", "_"))
                setattr(dev, attr, _typed(value))
            if "-x" in area:
                dev.br_x = float(area.get("-l", 0)) + float(area["-x"])
            if "-y" in area:
                dev.br_y = float(area.get("-t", 0)) + float(area["-y"])
            if progress is not None:
                progress(0, 0)
            done = threading.Event()

            def watch():  # cancel → sane_cancel, which makes the blocked sane_read return CANCELLED
                while not done.wait(0.05):
                    if cancel is not None and cancel.is_set():
                        dev.cancel()
                        return
            watcher = threading.Thread(target=watch, name="glossscan-sane-cancel", daemon=True)
            watcher.start()
            try:
                image = dev.arr_scan()
            except Exception as exc:
                if cancel is not None and cancel.is_set():
                    raise ScanCancelledError(f"the scan with {device} was cancelled; the pass was not kept") from exc
                raise ScannerError(f"scanning with {device} failed: {exc}; " + _advice_for_text(str(exc))) from exc
            finally:
                done.set()
                watcher.join()
            check_cancel(cancel)   # cancelled as the last line came in: the pass is not kept either
        finally:
            dev.close()
        image = np.asarray(image)
        if image.ndim == 2:
            image = image[..., None]
        if progress is not None:
            progress(image.shape[0], image.shape[0])
        return np.ascontiguousarray(image)


_SANE_READY = []


def _sane_init(sane):
    """sane_init once per process (python-sane keeps one SANE context)."""
    if not _SANE_READY:
        _SANE_READY.append(sane.init())


def _typed(value: str):
    if value in ("yes", "no"):
        return value == "yes"
    try:
        return int(value)
    except ValueError:
        try:
            return float(value)
        except ValueError:
            return value


def _code_for_text(text: str) -> int | None:
    """The SANE status a message names (cover open, jammed, …), or None."""
    t = text.casefold()
    for words, code in (("cover", 8), ("jam", 6), ("i/o", 9), ("busy", 3), ("no more doc", 7), ("denied", 11)):
        if words in t:
            return code
    return None


def _advice_for_text(text: str) -> str:
    code = _code_for_text(text)
    return SANE_STATUS[code][1] if code is not None else "check the scanner and resume the session"


#: a scanimage stderr line that reports why the scan stopped
_REPORTED = re.compile(r"sane_(start|read): ")
#: seconds scanimage may take to exit after reporting an error before it is killed
REPORTED_GRACE_S = 2.0


def _status_error(rc: int, stderr: str, what: str) -> ScannerError:
    lines = [line.strip() for line in stderr.splitlines() if line.strip()]
    said = lines[-1] if lines else "no message"
    code = rc if rc in SANE_STATUS else _code_for_text(said)   # killed after reporting: the text says which
    name, advice = SANE_STATUS.get(code, (f"exit status {rc}", _advice_for_text(said)))
    err = ScannerError(f"{what} failed: {said} ({name}); {advice}")
    err.status = code if code is not None else rc
    return err


def _pnm_header(buf: bytearray):
    """(width, height, channels, maxval, data offset) of a P5/P6 header in ``buf``, None if incomplete."""
    tokens, i, n = [], 0, len(buf)
    while len(tokens) < 4:
        while i < n and buf[i] in b" \t\r\n":
            i += 1
        if i < n and buf[i] == ord("#"):
            j = buf.find(b"\n", i)
            if j < 0:
                return None
            i = j + 1
            continue
        j = i
        while j < n and buf[j] not in b" \t\r\n":
            j += 1
        if j >= n:
            return None
        tokens.append(bytes(buf[i:j]))
        i = j
    if tokens[0] not in (b"P5", b"P6"):
        raise ScannerError(f"scanimage wrote a {tokens[0][:2]!r} image, not a P5/P6 PNM; a frontend/backend mismatch")
    return int(tokens[1]), int(tokens[2]), 3 if tokens[0] == b"P6" else 1, int(tokens[3]), i + 1
