"""The simulated scanner, the default backend: a synthetic sheet rendered under each plan light.

The renderer is the core's forward model (:func:`glossscan_core.synthetic.simulate_scan`:
Lambert + the simplified Torrance–Sparrow lobe of paper §3.3, read and shot noise, 8/16-bit
quantisation) unless a ``renderer`` is passed: any callable

    renderer(target, light, size_px, dpi) -> (H, W, 3) float32

returning linear values in docs/conventions.md units (a Lambertian of albedo ρ reads ρ·max(0, n·s)) for
``target`` "sheet", "white" (a Lambertian white of reflectance 1) or "dark" (every lamp off).
The backend then exposes, adds noise and quantises (``synthetic.quantise``, the noise of
``simulate_scan``'s defaults) as the forward model does, so both
renderers give sessions of the same kind.

A sheet turned by ``light.rotation`` degrees (counter-clockwise as seen from the sensor) on the
platen is rendered under the light as its own frame sees it, R_z(−rotation)·s, then turned in
the image with ``np.rot90`` (as ``synthetic.simulate_rotated_pass`` does): the file shows the
sheet turned, ``light.direction`` stays in the scanner frame (session.json ``rotation_deg``).

A real sheet does not lie in the same place for every pass, and a carriage does not move at
exactly the same speed: with ``placement_px`` or ``scale_error`` each sheet pass is placed by an
affine map drawn from the pass's seed (:func:`glossscan_core.synthetic.place`; the map is in the
result's metadata as ``placement``), so the registration at acquisition has something to find.
``margin_px`` lays the sheet on the matte platen lid (:func:`glossscan_core.synthetic.on_platen`):
its edges are what registration between lights uses on a sheet with no print.
"""

from __future__ import annotations

import threading
import time
import zlib
from typing import Callable

import numpy as np

from ..errors import ScanPlanError
from ..reflectance import render
from ..registration import Affine, rotate_direction
from ..scanner import FORWARD_MODEL_SHEETS
from ..synthetic import SheetMaps, on_platen, place, quantise, simulate_scan, synthetic_sheet
from .base import Backend, Capabilities, DeviceInfo, Light, ScanProgress, ScanResult, ScanSettings, check_cancel

__all__ = ["SimulatedBackend", "Renderer"]

Renderer = Callable[[str, Light, tuple, float], np.ndarray]
_BAND_ROWS = 32  # rows rendered between progress reports and cancel checks
MAX_PIXELS = 1 << 26  # the largest simulated scan, pixels (67 Mpx: A4 at 1000 dpi)


class SimulatedBackend(Backend):
    """A virtual flat-bed scanner that renders a synthetic sheet.

    kind, size_px, seed, sigma, k : the forward model's sheet (:func:`synthetic_sheet`, a kind of
        ``scanner.FORWARD_MODEL_SHEETS``); size_px is (height, width) in pixels when the scan
        settings give no area.
    exposure : scale of a pass (its light intensity in the session), < 1 leaves highlight headroom.
    seconds_per_pass : wall time a pass takes, spread over its bands (a real scan takes time;
        the kill -9 test relies on it).
    renderer : see the module docstring; None uses the core forward model.
    margin_px : platen lid around the sheet, px (0: the sheet fills the scan; forward model only).
    placement_px, scale_error, angle_deg : largest placement shift per axis (px), carriage scale
        error along the scan (fraction) and turn (°) of each sheet pass (module docstring).
    """

    name = "simulated"

    def __init__(self, kind: str = "print", size_px=(128, 128), seed: int = 0, sigma: float = 0.1,
                 k: float = 0.2, exposure: float = 0.5, seconds_per_pass: float = 0.0,
                 renderer: Renderer | None = None, margin_px: int = 0, placement_px: float = 0.0,
                 scale_error: float = 0.0, angle_deg: float = 0.0):
        if kind not in FORWARD_MODEL_SHEETS:
            raise ScanPlanError(f"unknown sheet kind {kind!r}; choose one of {', '.join(FORWARD_MODEL_SHEETS)}")
        self.kind, self.size_px, self.seed = kind, (int(size_px[0]), int(size_px[1])), int(seed)
        self.sigma, self.k, self.exposure = float(sigma), float(k), float(exposure)
        self.seconds_per_pass, self.renderer = float(seconds_per_pass), renderer
        self.margin_px, self.placement_px = int(margin_px), float(placement_px)
        self.scale_error, self.angle_deg = float(scale_error), float(angle_deg)
        if not (min(self.size_px) > 0 and self.size_px[0] * self.size_px[1] <= MAX_PIXELS):
            raise ScanPlanError(f"simulated scanner: a {self.size_px[1]} × {self.size_px[0]} px sheet is outside "
                                f"1..{MAX_PIXELS} pixels; give a size such as 128")
        if self.seed < 0 or not np.isfinite([self.seconds_per_pass, self.exposure, self.sigma, self.k]).all():
            raise ScanPlanError(f"simulated scanner: seed {seed} must be ≥ 0 and every number finite")
        if (self.margin_px < 0 or not 0 <= self.placement_px <= 1000 or not 0 <= self.scale_error < 0.1
                or not abs(self.angle_deg) <= 5 or self.seconds_per_pass < 0):
            raise ScanPlanError(f"simulated scanner: margin {margin_px} px, placement error {placement_px} px, scale "
                                f"error {scale_error}, angle {angle_deg}°: give a margin and placement error ≥ 0, "
                                "a scale error in [0, 0.1) and an angle within ±5°")
        self._check_margin(self.size_px)
        self._maps: dict = {}

    def config(self) -> dict:
        return {"backend": self.name, "kind": self.kind, "size_px": list(self.size_px), "seed": self.seed,
                "sigma": self.sigma, "k": self.k, "exposure": self.exposure,
                "seconds_per_pass": self.seconds_per_pass, "margin_px": self.margin_px,
                "placement_px": self.placement_px, "scale_error": self.scale_error, "angle_deg": self.angle_deg}

    def devices(self) -> list[DeviceInfo]:
        return [DeviceInfo("simulated:0", "GlossScan", "forward-model flat-bed", "virtual")]

    def capabilities(self, device: str = "") -> Capabilities:
        return Capabilities(None, (1.0, 4800.0, 0.0), (8, 16), ("Color", "Gray"), (216.0, 297.0), lamp_off_scan=True)

    def _size(self, settings: ScanSettings) -> tuple[int, int]:
        if settings.area_mm is None:
            return self.size_px
        _, _, w_mm, h_mm = settings.area_mm
        h, w = max(1, round(h_mm / 25.4 * settings.dpi)), max(1, round(w_mm / 25.4 * settings.dpi))
        if h * w > MAX_PIXELS:
            raise ScanPlanError(f"a {w_mm:g} × {h_mm:g} mm area at {settings.dpi:g} dpi is {w} × {h} px, more than "
                                f"the simulated scanner's {MAX_PIXELS} pixels; scan a smaller area or at a lower dpi")
        return h, w

    def _sheet(self, size, dpi, target) -> SheetMaps:
        key = (size, float(dpi), target)
        if key not in self._maps:
            m = self.margin_px
            self._check_margin(size)
            maps = synthetic_sheet(self.kind, (size[0] - 2 * m, size[1] - 2 * m), dpi, self.sigma, self.k, self.seed)
            maps = on_platen(maps, m) if m else maps
            if target != "sheet":  # a matte white reference, or nothing at all for a dark frame
                h, w = size
                normal = np.zeros((h, w, 3), np.float32)
                normal[..., 2] = 1.0
                zero = np.zeros((h, w), np.float32)
                albedo = np.full((h, w, 3), 1.0 if target == "white" else 0.0, np.float32)
                maps = SheetMaps(albedo, normal, zero, zero + self.sigma, zero, float(dpi))
            self._maps[key] = maps
        return self._maps[key]

    def scan(self, settings: ScanSettings, light: Light, target: str = "sheet",
             progress: ScanProgress | None = None, cancel: threading.Event | None = None,
             label: str = "") -> ScanResult:
        h, w = self._size(settings)
        # Noise is a pure function of the plan step (label, light, target): a resumed session equals an
        # uninterrupted one, byte for byte.
        seed = zlib.crc32(repr((self.seed, label, light.name, light.direction, light.rotation, target,
                                settings.dpi, settings.bit_depth)).encode())
        # light.direction is in the scanner frame; the turned sheet sees it as R_z(−rotation)·s.
        direction = rotate_direction(np.asarray(light.direction, np.float64), -light.rotation)
        bands = range(0, h, _BAND_ROWS)
        pause = self.seconds_per_pass / max(1, len(bands))
        out = np.empty((h, w, 3), np.uint16 if settings.bit_depth == 16 else np.uint8)
        placement = self._placement(seed) if target == "sheet" else None
        values = None
        if self.renderer is not None:
            check_cancel(cancel)
            values = np.asarray(self.renderer(target, light, (h, w), settings.dpi), np.float32)
        elif placement is not None:
            m = self._sheet((h, w), settings.dpi, target)
            values = render(m.albedo, m.normal, direction, m.sigma, m.k)
        if placement is not None:
            values = place(values, placement)
        for i, a in enumerate(bands):
            check_cancel(cancel)
            b = min(a + _BAND_ROWS, h)
            if values is None:
                m = self._sheet((h, w), settings.dpi, target)
                band = SheetMaps(m.albedo[a:b], m.normal[a:b], m.height[a:b], m.sigma[a:b], m.k[a:b], m.dpi)
                out[a:b] = simulate_scan(band, [direction], settings.bit_depth, self.exposure, seed=seed + i)[0]
            else:
                out[a:b] = quantise(self.exposure * values[a:b], settings.bit_depth, 3e-4, 2e-5, np.random.default_rng(seed + i))
            if pause:
                time.sleep(pause)
            if progress is not None:
                progress(b, h)
        if light.rotation % 360:
            out = np.ascontiguousarray(np.rot90(out, (light.rotation // 90) % 4, axes=(0, 1)))
        if not settings.colour:
            out = np.round(out.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)
                           ).astype(out.dtype)[..., None]
        meta = {"backend": self.name, "sheet": self.kind, "seed": self.seed, "exposure": self.exposure,
                "renderer": "forward model" if self.renderer is None else getattr(self.renderer, "__name__", "custom")}
        if placement is not None:
            meta["placement"] = placement.as_dict()
        return ScanResult(out, float(settings.dpi), meta)

    def _check_margin(self, size) -> None:
        if min(size) <= 2 * self.margin_px + 8:
            raise ScanPlanError(f"a {size[1]} × {size[0]} px scan leaves no sheet inside a {self.margin_px} px "
                                "platen margin; scan a larger area or give a smaller margin")

    def _placement(self, seed: int) -> Affine | None:
        """Where this pass's sheet lies (sheet pixels → scan pixels, before any turn), or None."""
        if not (self.placement_px or self.scale_error or self.angle_deg):
            return None
        rng = np.random.default_rng(seed + 104729)
        shift = rng.uniform(-self.placement_px, self.placement_px, 2)
        return Affine(float(shift[0]), float(shift[1]), float(rng.uniform(-self.angle_deg, self.angle_deg)),
                      1.0 + float(rng.uniform(-self.scale_error, self.scale_error)), 1.0)

