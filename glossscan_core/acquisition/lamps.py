"""The USB lamp controller: vendor-request protocol v1.0, the pyusb host, and the session's lamps.

The controller is a small USB device (any MCU with a USB device port) that dims or switches the
lamps the paper adds to a flat-bed scanner (§2, Figure 1): the second linear lamp at −45°, the
near-coaxial reflector lamp (0−δ°), point sources. It has one vendor-class interface (number 0)
and no endpoints besides EP0: every request is a control transfer, so it works through any
USB stack and through Linux FunctionFS (which routes interface-recipient requests by wIndex's
low byte).

Protocol v1.0 (little-endian; IN requests bmRequestType 0xC1, OUT 0x41; wIndex = 0, the
interface — FunctionFS hands a function wIndex rewritten to its interface number, so wIndex
carries nothing else)::

  bRequest  name           dir  wValue        wLength  data
  0x01      GET_INFO       IN   0             16       INFO_FORMAT
  0x02      SET_LEVELS     OUT  sequence no.  2·n      n × u16 level (0..65535), one per channel
  0x03      GET_STATE      IN   0             8 + 2·n  STATE_FORMAT + n × u16 level
  0x04      SET_WATCHDOG   OUT  timeout ms    0        -
  0x05      PING           OUT  0             0        -

  INFO_FORMAT  "<4sBBBBHHHH": magic b"GLMP", protocol major, minor, channels n, level bits (16),
               watchdog ms (now), watchdog min ms, watchdog max ms, firmware version
  STATE_FORMAT "<HBBHH": sequence no. of the last SET_LEVELS applied, flags (bit 0: the
               watchdog turned the lamps off), channels n, watchdog ms, ms since the last request
               (saturating at 65535)

The device STALLs every request whose header it cannot accept: an unknown bRequest, a wrong
direction, wLength ≠ the table's (so SET_LEVELS for another channel count), or a watchdog timeout outside [min, max] (0 is outside: the watchdog cannot be switched off). Only
the header is checked, because a FunctionFS device acknowledges OUT data as soon as it is read
(docs/conventions.md, Blender facts). **Watchdog**: when no request has arrived for the watchdog time, the device sets
every level to 0 and raises flag bit 0 until the next SET_LEVELS. Any request counts as the
host being alive; during a scan the host PINGs every ``watchdog/4``.

The host reads every SET_LEVELS back with GET_STATE (sequence number and levels must match),
and maps libusb's errors: no device (unplugged), pipe error (stall: a request refused) and
timeout, each to a :class:`~glossscan_core.errors.LampControllerError` that says what to do.
The reference firmware model (:mod:`.lamp_firmware`) implements the device side.
"""

from __future__ import annotations

import contextlib
import errno as _errno
import struct
import threading
from dataclasses import dataclass

from ..errors import LampControllerError
from .base import Light
from .plan import Step
from .runner import Lights

__all__ = ["LampController", "LampState", "LampInfo", "ControllerLights", "VENDOR_ID", "PRODUCT_ID",
           "REQ_GET_INFO", "REQ_SET_LEVELS", "REQ_GET_STATE", "REQ_SET_WATCHDOG", "REQ_PING",
           "INFO_FORMAT", "STATE_FORMAT", "MAGIC", "PROTOCOL_VERSION", "FLAG_WATCHDOG_TRIPPED"]

#: pid.codes' open-hardware vendor id; the product id is this project's (allocate your own for a product).
VENDOR_ID, PRODUCT_ID = 0x1209, 0x6C67
PROTOCOL_VERSION = (1, 0)
MAGIC = b"GLMP"
REQ_GET_INFO, REQ_SET_LEVELS, REQ_GET_STATE, REQ_SET_WATCHDOG, REQ_PING = 0x01, 0x02, 0x03, 0x04, 0x05
RT_IN, RT_OUT = 0xC1, 0x41  # vendor, interface recipient
INTERFACE = 0
INFO_FORMAT = "<4sBBBBHHHH"
STATE_FORMAT = "<HBBHH"
FLAG_WATCHDOG_TRIPPED = 0x01
FULL = 65535


@dataclass(frozen=True)
class LampInfo:
    """GET_INFO: protocol version, channel count, level resolution and watchdog limits (ms)."""

    protocol: tuple[int, int]
    channels: int
    level_bits: int
    watchdog_ms: int
    watchdog_min_ms: int
    watchdog_max_ms: int
    firmware: int


@dataclass(frozen=True)
class LampState:
    """GET_STATE: last applied sequence number, flags, levels (0..65535), watchdog ms, ms since host."""

    sequence: int
    flags: int
    levels: tuple[int, ...]
    watchdog_ms: int
    ms_since_host: int

    @property
    def watchdog_tripped(self) -> bool:
        return bool(self.flags & FLAG_WATCHDOG_TRIPPED)


def _usb_error(exc, what: str) -> LampControllerError:
    """A libusb error (through pyusb) as a LampControllerError saying what happened and what to do."""
    import usb.core
    code = getattr(exc, "errno", None)
    if isinstance(exc, usb.core.USBTimeoutError) or code == _errno.ETIMEDOUT:
        return LampControllerError(f"the lamp controller did not answer {what} in time (USB timeout); it may be "
                                   "hung: unplug and replug it, then resume the session")
    if code == _errno.ENODEV:
        return LampControllerError(f"the lamp controller was unplugged (or lost power) during {what}; plug it back "
                                   "in and resume the session (the unfinished pass will be scanned again)")
    if code == _errno.EPIPE:
        return LampControllerError(f"the lamp controller refused {what} (USB stall): its firmware does not accept "
                                   "this request; check that it speaks protocol 1.0 and has enough channels")
    return LampControllerError(f"USB error during {what}: {exc}; check the cable, then resume the session")


class LampController:
    """Host side of protocol v1.0 over pyusb. Use :meth:`open`; every method may raise
    LampControllerError (unplugged, stall, timeout, wrong answer)."""

    def __init__(self, device, timeout_ms: int = 500):
        self.device, self.timeout_ms = device, int(timeout_ms)
        self._sequence = 0
        self._lock = threading.Lock()
        self.info = self._read_info()
        state = self.state()
        self._sequence = state.sequence

    @classmethod
    def open(cls, vid: int = VENDOR_ID, pid: int = PRODUCT_ID, backend=None, serial: str | None = None,
             timeout_ms: int = 500) -> "LampController":
        """The first controller with ``vid``:``pid`` (and ``serial``) on ``backend`` (None: pyusb's
        default, libusb 1.0; on Windows and macOS the libusb-package wheel provides it)."""
        import usb.core
        if backend is None:
            backend = _default_backend()
        try:
            found = list(usb.core.find(find_all=True, idVendor=vid, idProduct=pid, backend=backend))
        except usb.core.NoBackendError as exc:
            raise LampControllerError("pyusb finds no libusb; install libusb 1.0 (Debian: libusb-1.0-0) or "
                                      "pip install libusb-package") from exc
        except usb.core.USBError as exc:
            raise _usb_error(exc, "the search for lamp controllers") from exc
        if serial is not None:
            found = [d for d in found if _serial(d) == serial]
        if not found:
            raise LampControllerError(f"no lamp controller {vid:04x}:{pid:04x}{' serial ' + serial if serial else ''} "
                                      "is plugged in; check the cable (lsusb lists it), or its udev permissions")
        return cls(found[0], timeout_ms)

    # ---------------------------------------------------------------- transfers
    def _in(self, request: int, length: int, what: str, value: int = 0) -> bytes:
        import usb.core
        with self._lock:
            try:
                data = self.device.ctrl_transfer(RT_IN, request, value, INTERFACE, length, self.timeout_ms)
            except usb.core.USBError as exc:
                raise _usb_error(exc, what) from exc
        data = bytes(data)
        if len(data) != length:
            raise LampControllerError(f"the lamp controller answered {what} with {len(data)} bytes, not {length}; "
                                      "its firmware does not speak protocol 1.0")
        return data

    def _out(self, request: int, value: int, data: bytes, what: str) -> None:
        import usb.core
        with self._lock:
            try:
                n = self.device.ctrl_transfer(RT_OUT, request, value, INTERFACE, data,
                                              self.timeout_ms)
            except usb.core.USBError as exc:
                raise _usb_error(exc, what) from exc
        if n != len(data):
            raise LampControllerError(f"the lamp controller took {n} of {len(data)} bytes of {what}")

    def _read_info(self) -> LampInfo:
        raw = self._in(REQ_GET_INFO, struct.calcsize(INFO_FORMAT), "GET_INFO")
        magic, major, minor, channels, bits, wd, wd_min, wd_max, fw = struct.unpack(INFO_FORMAT, raw)
        if magic != MAGIC:
            raise LampControllerError(f"the USB device answers GET_INFO with magic {magic!r}, not {MAGIC!r}: it is "
                                      "not a GlossScan lamp controller (check --lamp-vid/--lamp-pid)")
        if major != PROTOCOL_VERSION[0]:
            raise LampControllerError(f"the lamp controller speaks protocol {major}.{minor}; this host speaks "
                                      f"{PROTOCOL_VERSION[0]}.x: update the firmware or glossscan")
        if channels < 1:
            raise LampControllerError("the lamp controller reports 0 channels")
        return LampInfo((major, minor), channels, bits, wd, wd_min, wd_max, fw)

    # ---------------------------------------------------------------- requests
    @property
    def channels(self) -> int:
        return self.info.channels

    def state(self) -> LampState:
        """GET_STATE: what the lamps are doing now."""
        n = self.info.channels
        raw = self._in(REQ_GET_STATE, struct.calcsize(STATE_FORMAT) + 2 * n, "GET_STATE")
        seq, flags, channels, wd, since = struct.unpack_from(STATE_FORMAT, raw)
        if channels != n:
            raise LampControllerError(f"GET_STATE reports {channels} channels but GET_INFO said {n}")
        levels = struct.unpack_from(f"<{n}H", raw, struct.calcsize(STATE_FORMAT))
        return LampState(seq, flags, levels, wd, since)

    def set_levels(self, levels) -> LampState:
        """Set every channel (levels in [0, 1], one per channel, or {channel: level} with the rest 0),
        then read the state back: the sequence number and levels must be the ones sent."""
        n = self.info.channels
        if isinstance(levels, dict):
            bad = [c for c in levels if not 0 <= int(c) < n]
            if bad:
                raise LampControllerError(f"lamp channel(s) {bad} do not exist: the controller has channels 0..{n - 1}")
            levels = [float(levels.get(c, 0.0)) for c in range(n)]
        levels = list(levels)
        if len(levels) != n or any(not 0.0 <= v <= 1.0 for v in levels):
            raise LampControllerError(f"give {n} lamp levels in [0, 1], got {levels}")
        codes = tuple(int(round(v * FULL)) for v in levels)
        self._sequence = (self._sequence + 1) & 0xFFFF
        self._out(REQ_SET_LEVELS, self._sequence, struct.pack(f"<{n}H", *codes), "SET_LEVELS")
        state = self.state()
        if state.sequence != self._sequence or state.levels != codes:
            raise LampControllerError(f"the lamp controller did not apply SET_LEVELS #{self._sequence} (it reports "
                                      f"#{state.sequence} with levels {state.levels}, expected {codes})")
        return state

    def off(self) -> LampState:
        return self.set_levels([0.0] * self.info.channels)

    def ping(self) -> None:
        self._out(REQ_PING, 0, b"", "PING")

    def set_watchdog(self, ms: int) -> None:
        """Watchdog time, milliseconds, within the device's [min, max] (it refuses 0: always on)."""
        if not self.info.watchdog_min_ms <= ms <= self.info.watchdog_max_ms:
            raise LampControllerError(f"watchdog {ms} ms lies outside the controller's "
                                      f"{self.info.watchdog_min_ms}..{self.info.watchdog_max_ms} ms")
        self._out(REQ_SET_WATCHDOG, int(ms), b"", "SET_WATCHDOG")
        self.info = self._read_info()

    @contextlib.contextmanager
    def keepalive(self, interval_s: float | None = None):
        """PING in a thread while the body runs; a USB error there is raised when the body ends."""
        interval = interval_s if interval_s is not None else self.info.watchdog_ms / 4000.0
        stop, failure = threading.Event(), []

        def run():
            while not stop.wait(interval):
                try:
                    self.ping()
                except LampControllerError as exc:
                    failure.append(exc)
                    return
        thread = threading.Thread(target=run, name="lamp-keepalive", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()
        if failure:
            raise failure[0]


def _serial(device) -> str | None:
    try:
        return device.serial_number
    except Exception:
        return None


def _default_backend():
    """pyusb's libusb 1.0 backend, from libusb-package's bundled library where that is installed."""
    try:
        import libusb_package
        return libusb_package.get_libusb1_backend()
    except ImportError:
        return None


class ControllerLights(Lights):
    """Session lamps through a :class:`LampController`: each step's ``light.levels`` (all 0 for a
    dark frame); the controller is pinged during the scan and checked after it: if the lamps went
    off (watchdog) or the controller vanished, the pass is not kept."""

    kind = "usb"

    def __init__(self, controller: LampController):
        self.controller = controller
        self._expected = None

    def set(self, light: Light | None, step: Step) -> None:
        levels = {} if light is None else {int(c): float(v) for c, v in light.levels.items()}
        state = self.controller.set_levels(levels)
        self._expected = state

    @contextlib.contextmanager
    def during_scan(self):
        with self.controller.keepalive():
            yield
        state = self.controller.state()
        if self._expected is not None and (state.watchdog_tripped or state.sequence != self._expected.sequence
                                           or state.levels != self._expected.levels):
            raise LampControllerError("the lamps changed during the scan (the controller's watchdog switched them "
                                      f"off: flags {state.flags:#x}, levels {state.levels}); the pass was not kept. "
                                      "Resume the session to scan it again")

    def off(self) -> None:
        with contextlib.suppress(LampControllerError):
            self.controller.off()
