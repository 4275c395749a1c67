"""The one interface every source of scans implements, and the values it passes around.

A :class:`Backend` lists its devices, tells a device's :class:`Capabilities` and scans with
:class:`ScanSettings` into a :class:`ScanResult`: an (H, W, C) uint16 (or uint8) image, row 0 at
the top of the image (the sheet frame's +y end, docs/conventions.md), with its dpi and metadata.

Lights are not a backend's business, except for the simulator, which must know what to render:
every scan gets the :class:`Light` of its plan step and the ``target`` on the platen ("sheet",
"white" reference, or "dark" for a frame with every lamp off); real scanners ignore both and
the session runner switches the lamps (lamp controller or manual prompts) before the scan.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import ScanCancelledError

__all__ = ["Backend", "Capabilities", "DeviceInfo", "Light", "ScanResult", "ScanSettings",
           "ScanProgress", "TARGETS", "check_cancel"]

#: What lies on the platen during a scan.
TARGETS = ("sheet", "white", "dark")

#: progress(lines_done, lines_total) during one scan; lines_total is 0 when unknown.
ScanProgress = Callable[[int, int], None]


@dataclass(frozen=True)
class DeviceInfo:
    """A device a backend can scan with. ``name`` is what :class:`ScanSettings` needs."""

    name: str
    vendor: str = ""
    model: str = ""
    kind: str = ""


@dataclass(frozen=True)
class Capabilities:
    """What a device can do, as read from it (``scanimage -A`` for SANE), not assumed.

    resolutions : allowed dpi values, or None when ``resolution_range`` applies.
    resolution_range : (min, max, step) dpi, or None.
    bit_depths : bits per sample offered in colour mode.
    modes : scan modes as the device names them ("Color", "Gray", ...).
    area_mm : (width, height) of the largest scan area, millimetres.
    lamp_off_scan : the device can scan with its own lamp off (SANE genesys ``--lamp-off-scan``),
        so that an external lamp alone lights the sheet.
    options : every option the device reports, name -> description dict (backend specific).
    """

    resolutions: tuple[float, ...] | None
    resolution_range: tuple[float, float, float] | None
    bit_depths: tuple[int, ...]
    modes: tuple[str, ...]
    area_mm: tuple[float, float]
    lamp_off_scan: bool = False
    options: dict = field(default_factory=dict, compare=False, repr=False)

    def supports_dpi(self, dpi: float) -> bool:
        if self.resolutions is not None:
            return any(abs(dpi - r) < 1e-6 for r in self.resolutions)
        if self.resolution_range is not None:
            lo, hi, step = self.resolution_range
            return lo - 1e-6 <= dpi <= hi + 1e-6 and (step <= 0 or abs((dpi - lo) / step - round((dpi - lo) / step)) < 1e-6)
        return True

    def describe_dpi(self) -> str:
        if self.resolutions is not None:
            return ", ".join(f"{r:g}" for r in self.resolutions)
        if self.resolution_range is not None:
            lo, hi, step = self.resolution_range
            return f"{lo:g}..{hi:g}" + (f" in steps of {step:g}" if step > 0 else "")
        return "any"


@dataclass(frozen=True)
class ScanSettings:
    """How to scan one pass.

    device : a :attr:`DeviceInfo.name` ("" picks the backend's default device).
    dpi : resolution, pixels per inch (25.4 mm).
    bit_depth : 16 (default) or 8 bits per sample.
    colour : True for RGB, False for grey.
    area_mm : (left, top, width, height) on the platen in millimetres, or None for all of it.
    lamp_off : scan with the scanner's own lamp off (an external lamp lights the sheet).
    extra : further device options, name -> value (e.g. SANE's {"test-picture": "Grid"}).
    """

    device: str = ""
    dpi: float = 300.0
    bit_depth: int = 16
    colour: bool = True
    area_mm: tuple[float, float, float, float] | None = None
    lamp_off: bool = False
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Light:
    """The light of one plan step.

    direction : unit vector from the sheet toward the light (z > 0), in the scanner frame (the
        sheet frame of docs/conventions.md for an unturned sheet).
    role : "diffuse" (a lamp) or "specular" (the near-coaxial reflector).
    scanner_lamp : the scanner's own lamp lights this pass (else it is switched off and an
        external lamp, a lamp controller channel or a manual lamp, lights the sheet).
    levels : lamp controller channel levels in [0, 1] for this pass ({} when none is used).
    rotation : degrees the sheet is turned on the platen for this pass (0/90/180/270,
        counter-clockwise as seen from the sensor); ``direction`` stays in the scanner frame.
    """

    name: str
    direction: tuple[float, float, float]
    role: str = "diffuse"
    scanner_lamp: bool = True
    levels: dict = field(default_factory=dict)
    rotation: int = 0
    intensity: float = 1.0

    def to_json(self) -> dict:
        return {"name": self.name, "direction": list(self.direction), "role": self.role,
                "scanner_lamp": self.scanner_lamp, "levels": {str(k): v for k, v in self.levels.items()},
                "rotation": self.rotation, "intensity": self.intensity}

    @classmethod
    def from_json(cls, raw: dict) -> "Light":
        return cls(str(raw["name"]), tuple(float(c) for c in raw["direction"]), raw.get("role", "diffuse"),
                   bool(raw.get("scanner_lamp", True)), {int(k): float(v) for k, v in raw.get("levels", {}).items()},
                   int(raw.get("rotation", 0)), float(raw.get("intensity", 1.0)))


@dataclass
class ScanResult:
    """One scanned image: (H, W, C) uint16 or uint8, row 0 at the top; dpi; free metadata."""

    image: np.ndarray
    dpi: float
    metadata: dict = field(default_factory=dict)

    @property
    def bit_depth(self) -> int:
        return 16 if self.image.dtype == np.uint16 else 8


def check_cancel(cancel: threading.Event | None) -> None:
    """Raise ScanCancelledError when ``cancel`` is set."""
    if cancel is not None and cancel.is_set():
        raise ScanCancelledError("the scan was cancelled; finished passes are kept, run "
                                 "`glossscan scan resume FOLDER` to go on")


class Backend(ABC):
    """A source of scans. Subclasses set ``name`` (the CLI's --backend value)."""

    name = ""

    @abstractmethod
    def devices(self) -> list[DeviceInfo]:
        """The devices this backend can scan with now."""

    @abstractmethod
    def capabilities(self, device: str = "") -> Capabilities:
        """What ``device`` can do (read from the device where the backend can)."""

    @abstractmethod
    def scan(self, settings: ScanSettings, light: Light, target: str = "sheet",
             progress: ScanProgress | None = None, cancel: threading.Event | None = None,
             label: str = "") -> ScanResult:
        """Scan one pass. ``label`` names the scan (the plan step's file) in logs and metadata.

        Raises ScannerError on device errors, ScanCancelledError on cancel.
        """

    def config(self) -> dict:
        """JSON-able description from which :func:`make_backend` rebuilds this backend (resume)."""
        return {"backend": self.name}

    def close(self) -> None:
        """Release the device (default: nothing to do)."""
