"""Scan plans: which lights, rotations, dark frames, white references and drift pass to scan.

A plan expands into :class:`Step` s, scanned in this order (so the user moves things as
rarely as possible):

1. a dark frame per light (every lamp off, the scanner's own lamp off: needs lamp-off-scan),
2. a white reference per light (the white target on the platen),
3. the sheet under each light (turned as the light's ``rotation`` says),
4. the first sheet pass again, to measure the drift of lamp and sensor over the session.

Plans are JSON (``ScanPlan.to_json``); the session journal keeps the plan it was started with,
so a resumed session scans exactly the remaining steps.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import ScanPlanError, printable
from ..geometry import direction_from_angles
from ..scanner import GEOMETRIES
from .base import Light, ScanSettings

__all__ = ["ScanPlan", "Step", "plan_from_geometry", "load_plan", "KINDS"]

KINDS = ("dark", "white", "sheet", "drift")


@dataclass(frozen=True)
class Step:
    """One scan of a plan. ``light`` indexes ScanPlan.lights; ``target`` is what lies on the platen."""

    index: int
    kind: str
    light: int
    file: str

    @property
    def target(self) -> str:
        return {"dark": "dark", "white": "white"}.get(self.kind, "sheet")


@dataclass(frozen=True)
class ScanPlan:
    """Lights and settings of a session.

    lights : one :class:`Light` per sheet pass.
    settings : scan settings shared by every pass (dpi, bit depth, area, device).
    dark, white, drift : scan a dark frame / white reference per light, and repeat the first pass.
    white_reflectance : reflectance of the white target (session.json ``white_reflectance``).
    file_format : "png" or "tiff" (16-bit files either way).
    """

    lights: tuple[Light, ...]
    settings: ScanSettings = field(default_factory=ScanSettings)
    dark: bool = True
    white: bool = True
    drift: bool = True
    white_reflectance: float = 1.0
    file_format: str = "png"

    def __post_init__(self):
        if not self.lights:
            raise ScanPlanError("a scan plan needs at least one light")
        names = [light.name for light in self.lights]
        if len(set(names)) != len(names):
            raise ScanPlanError(f"light names must be distinct, got {names}")
        for light in self.lights:
            s = np.asarray(light.direction, float)
            if s.shape != (3,) or not np.isfinite(s).all() or abs(np.linalg.norm(s) - 1) > 1e-3 or s[2] <= 0:
                raise ScanPlanError(f"light {light.name!r}: direction {list(light.direction)} must be a unit "
                                    "vector toward the light with z > 0 (docs/conventions.md)")
            if not (np.isfinite(light.intensity) and light.intensity > 0):
                raise ScanPlanError(f"light {light.name!r}: intensity {light.intensity} must be a positive number")
            if light.role not in ("diffuse", "specular"):
                raise ScanPlanError(f"light {light.name!r}: role {light.role!r} is not 'diffuse' or 'specular'")
            if light.rotation not in (0, 90, 180, 270):
                raise ScanPlanError(f"light {light.name!r}: rotation {light.rotation} must be 0, 90, 180 or 270")
            if any(not 0.0 <= v <= 1.0 for v in light.levels.values()):
                raise ScanPlanError(f"light {light.name!r}: lamp levels {light.levels} must lie in [0, 1]")
        if self.settings.bit_depth not in (8, 16):
            raise ScanPlanError(f"bit depth {self.settings.bit_depth} must be 8 or 16")
        if not (np.isfinite(self.settings.dpi) and self.settings.dpi > 0):
            raise ScanPlanError(f"dpi {self.settings.dpi} must be a positive number")
        area = self.settings.area_mm
        if area is not None and (len(area) != 4 or not np.isfinite(area).all() or min(area[:2]) < 0
                                 or min(area[2:]) <= 0):
            raise ScanPlanError(f"scan area {list(area)} must be LEFT, TOP, WIDTH, HEIGHT in millimetres "
                                "(left and top ≥ 0, width and height > 0)")
        if self.file_format not in ("png", "tiff"):
            raise ScanPlanError(f"file format {self.file_format!r} must be 'png' or 'tiff'")
        if not 0 < self.white_reflectance <= 1:
            raise ScanPlanError(f"white reflectance {self.white_reflectance} must lie in (0, 1]")

    def steps(self) -> list[Step]:
        ext = "tif" if self.file_format == "tiff" else "png"
        out: list[Step] = []

        def add(kind, i, stem):
            out.append(Step(len(out), kind, i, f"{stem}.{ext}"))

        if self.dark:
            for i in range(len(self.lights)):
                add("dark", i, f"dark_{i + 1:02d}")
        if self.white:
            for i in range(len(self.lights)):
                add("white", i, f"white_{i + 1:02d}")
        for i in range(len(self.lights)):
            add("sheet", i, f"pass_{i + 1:02d}")
        if self.drift:
            add("drift", 0, "drift_01")
        return out

    def to_json(self) -> dict:
        s = self.settings
        return {"lights": [light.to_json() for light in self.lights],
                "settings": {"device": s.device, "dpi": s.dpi, "bit_depth": s.bit_depth, "colour": s.colour,
                             "area_mm": None if s.area_mm is None else list(s.area_mm), "extra": dict(s.extra)},
                "dark": self.dark, "white": self.white, "drift": self.drift,
                "white_reflectance": self.white_reflectance, "file_format": self.file_format}

    @classmethod
    def from_json(cls, raw: dict) -> "ScanPlan":
        try:
            if not isinstance(raw, dict) or not isinstance(raw.get("settings", {}), dict):
                raise TypeError("the plan and its settings must be JSON objects")
            st = raw.get("settings", {})
            area = st.get("area_mm")
            settings = ScanSettings(str(st.get("device", "")), float(st.get("dpi", 300.0)), int(st.get("bit_depth", 16)),
                                    bool(st.get("colour", True)), None if area is None else tuple(float(a) for a in area),
                                    False, dict(st.get("extra", {})))
            return cls(tuple(Light.from_json(light) for light in raw["lights"]), settings, bool(raw.get("dark", True)),
                       bool(raw.get("white", True)), bool(raw.get("drift", True)),
                       float(raw.get("white_reflectance", 1.0)), str(raw.get("file_format", "png")))
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as exc:
            raise ScanPlanError(f"the scan plan is malformed ({type(exc).__name__}: {exc}); see "
                                "glossscan_core/acquisition/plan.py for its fields") from exc


def plan_from_geometry(geometry: str = "three-light", dpi: float = 300.0, bit_depth: int = 16, *,
                       device: str = "", area_mm=None, lamp_channels: dict | None = None,
                       rotations: bool = False, external: bool = True, extra: dict | None = None,
                       **options) -> ScanPlan:
    """A plan for one of the paper's scanner geometries (``synthetic.GEOMETRIES``, Figure 1).

    The first light is the scanner's own lamp; every other light is an external lamp, switched
    through lamp controller channel ``lamp_channels[name]`` (default: channel index = light
    index − 1) with the scanner's lamp off. With ``rotations`` the plan instead rescans the
    sheet under the scanner's own lamp turned by 0/90/180/270° (rotate-and-rescan), plus the
    other lights of the geometry that are not a 45° lamp. ``external`` False keeps only the
    passes the scanner's own lamp lights (a scanner without lamp-off-scan can do no other).
    ``extra``: further device options for every pass (ScanSettings.extra).
    """
    if geometry not in GEOMETRIES:
        raise ScanPlanError(f"unknown geometry {geometry!r}; choose one of {', '.join(GEOMETRIES)}")
    entries = GEOMETRIES[geometry]
    lights = []
    if rotations:
        role, elev, az, name = entries[0]
        d = tuple(round(float(c), 9) for c in direction_from_angles(elev, az))
        for r in (0, 90, 180, 270):
            # The direction stays in the scanner frame; session.Pass.sheet_direction turns it back.
            lights.append(Light(f"{name} sheet {r}°", d, role, True, {}, r))
        entries = [e for e in entries[1:] if e[0] == "specular"]
    if not external:   # nor dark frames: they need the scanner's lamp off too
        entries = [] if rotations else entries[:1]
        options["dark"] = False
    for i, (role, elev, az, name) in enumerate(entries):
        d = tuple(round(float(c), 9) for c in direction_from_angles(elev, az))
        first = i == 0 and not rotations
        channel = None if first else (lamp_channels or {}).get(name, len(lights) - (0 if rotations else 1))
        lights.append(Light(name, d, role, first, {} if channel is None else {int(channel): 1.0}))
    settings = ScanSettings(device, float(dpi), int(bit_depth), True, None if area_mm is None else tuple(area_mm),
                            extra=dict(extra or {}))
    return ScanPlan(tuple(lights), settings, **options)


def load_plan(path) -> ScanPlan:
    """Read a plan JSON file (the format of ScanPlan.to_json)."""
    p = Path(path)
    try:
        raw = json.loads(p.read_bytes())
    except (OSError, ValueError, RecursionError) as exc:
        raise ScanPlanError(f"cannot read the scan plan {printable(p)}: "
                            f"{getattr(exc, 'strerror', None) or type(exc).__name__}") from exc
    # a session's scan-plan.json holds the plan beside the backend it was scanned with
    return ScanPlan.from_json(raw["plan"] if isinstance(raw, dict) and isinstance(raw.get("plan"), dict) else raw)


def with_settings(plan: ScanPlan, **changes) -> ScanPlan:
    """The plan with some scan settings replaced."""
    return replace(plan, settings=replace(plan.settings, **changes))
