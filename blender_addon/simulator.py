"""The simulated scanner: synthetic sheets rendered by Cycles under the scanner's lights.

A sheet is a height field (mm) with spatially varying albedo and a label map of gloss
materials. It becomes a mesh with one vertex per pixel centre (plus a one-pixel rim), smooth
shading with the analytic normals as custom normals, and a material that is either

* ``glossy``: Diffuse BSDF + Glossy BSDF (Beckmann) added, whose simplified Torrance–Sparrow
  lobe (paper §3.3, eq. 1) is known in closed form (:func:`glossy_from_torrance_sparrow`), or
* ``principled``: a Principled BSDF (GGX) set through
  ``glossscan_core.microfacet.principled_from_torrance_sparrow``.

Either way the σ and k written as truth are *measured* the way the paper obtained its ground
truth (§6): a flat patch of each material lit from −40° to 40° in 5° steps, seen from +z, the
specular component fitted with eq. (5) by ``glossscan_core.gloss`` (:func:`goniometric_fit`).

The scanner (paper Figure 1): the geometries of ``glossscan_core.synthetic.GEOMETRIES`` and
rotate-and-rescan, with the lamps as directional suns of strength π (docs/conventions.md, Blender facts: a Lambertian of
albedo ρ then reads ρ·cos θ, the pixel units of docs/conventions.md) or, as an option, as a linear lamp of
finite length and distance moved like a carriage (rendered in bands, calibrated by a white
reference rendered the same way). Shot and read noise and 8/16-bit quantisation follow
``glossscan_core.synthetic.simulate_scan``'s model. The output is a session folder (format v1)
plus the true maps in ``truth/`` (``glossscan_core.synthetic.write_truth``).

Everything is rendered in a temporary scene that is removed afterwards with every datablock it
created, because inside Blender this runs in the user's file. The world is black (docs/conventions.md, Blender facts).
"""
import json
import math
import os
import sys
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import imagecodecs
import numpy as np
from mathutils import Vector
from scipy.ndimage import gaussian_filter

from glossscan_core.errors import GlossScanError
from glossscan_core.geometry import direction_from_angles
from glossscan_core.gloss.fit import MATTE_SIGMA, fit_region
from glossscan_core.imageio import atomic_write_bytes, atomic_write_text, read_exr, write_exr
from glossscan_core.scanner import GEOMETRIES, REFLECTOR_DELTA_DEG
from glossscan_core.session import session_document, write_session
from glossscan_core.synthetic import SheetMaps, gaussian_bumps, normals_from_height, write_truth

#: rotate-and-rescan: the scanner lamp (45°, −y side) with the sheet turned by these angles
#: (counter-clockwise seen from the sensor), plus the reflector pass unturned.
ROTATIONS_DEG = (0, 90, 180, 270)
ALL_GEOMETRIES = (*GEOMETRIES, "rotate-and-rescan")
MATERIAL_VARIANTS = ("glossy", "principled")
#: the paper's goniometric ground truth (§6): light from −40° to 40° in 5° steps, viewer +z.
GONIO_ANGLES_DEG = tuple(range(-40, 41, 5))
#: light angles outside the fit where the fitted lobe is checked against Cycles: the scanner's 45°
#: lamps (α = 22.5°) lie just beyond the fit's α ≤ 20°.
GONIO_CHECK_DEG = (45, 50)
#: sun strength that makes a Lambertian read ρ·cos θ (docs/conventions.md, Blender facts; measured exact at 1-px box filter).
SUN_STRENGTH = math.pi


class SimulatorError(GlossScanError):
    """A request to the simulated scanner that cannot be rendered (unknown sheet, geometry, ...)."""


# --------------------------------------------------------------------------- sheets
@dataclass
class GlossMaterial:
    """One gloss material: the simplified Torrance–Sparrow σ (rad) and k (pixel units) it is made for."""

    name: str
    sigma: float
    k: float


@dataclass
class SheetSpec:
    """What the renderer needs: height (H, W) mm, albedo (H, W, 3) linear, labels (H, W) int into materials."""

    kind: str
    height: np.ndarray
    albedo: np.ndarray
    labels: np.ndarray
    materials: list
    dpi: float
    notes: str = ""
    extra: dict = field(default_factory=dict)


def _smooth_noise(rng, shape, scale_px):
    """Zero-mean, unit-std smooth random field with correlation length ``scale_px``."""
    f = gaussian_filter(rng.standard_normal(shape), scale_px, mode="wrap")
    return (f - f.mean()) / max(f.std(), 1e-12)


def _blocks_mask(rng, shape, n, min_px, max_px):
    """Union of ``n`` random axis-aligned rectangles (a stand-in for printed/embossed glyphs)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    mask = np.zeros(shape, bool)
    for _ in range(n):
        bh, bw = rng.integers(min_px, max_px, 2)
        y0, x0 = rng.integers(0, h - bh), rng.integers(0, w - bw)
        mask |= (yy >= y0) & (yy < y0 + bh) & (xx >= x0) & (xx < x0 + bw)
    return mask


def _fibres(rng, shape, n, length_px, width_px):
    """Height (unit peak) of ``n`` straight fibres of random orientation, rasterised and blurred."""
    h, w = shape
    acc = np.zeros(shape, np.float64)
    t = np.linspace(0.0, 1.0, 4 * int(length_px[1]))
    centres = rng.uniform(0, 1, (n, 2)) * (h, w)
    angles = rng.uniform(0, np.pi, n)
    lengths = rng.uniform(*length_px, n)
    ys = centres[:, :1] + (t - 0.5) * (lengths * np.sin(angles))[:, None]
    xs = centres[:, 1:] + (t - 0.5) * (lengths * np.cos(angles))[:, None]
    ok = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
    np.add.at(acc, (ys[ok].astype(int), xs[ok].astype(int)), 1.0)
    acc = gaussian_filter(np.minimum(acc, 4.0), width_px)
    return acc / max(acc.max(), 1e-12)


def make_sheet(kind="bumps", size=256, dpi=300.0, seed=0):
    """The synthetic sheet ``kind`` ∈ SHEET_KINDS of ``size`` px square at ``dpi``; a :class:`SheetSpec`.

    bumps: Gaussian bumps as in the paper's Figure 5, uniform colour and gloss;
    emboss: raised glyph-like blocks (0.06 mm), cream card; crumple: creased paper (folds of
    random direction); print: two materials (glossy ink on matte paper) on a gently bumped sheet;
    gold: a uniform gold-sticker-like metal with a hammered relief; fibre: matte paper fibres;
    bump: one Gaussian bump under a smooth colour gradient; flat: a plane (for checks).
    """
    if kind not in SHEET_KINDS:
        raise SimulatorError(f"unknown sheet kind {kind!r}; choose one of {', '.join(SHEET_KINDS)}")
    rng = np.random.default_rng(seed)
    shape = (int(size), int(size))
    h, w = shape
    pitch = 25.4 / dpi
    extent = size * pitch                                  # mm
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    labels = np.zeros(shape, np.int32)
    albedo = np.empty((h, w, 3), np.float32)
    if kind == "flat":
        height = np.zeros(shape)
        albedo[:] = (0.7, 0.6, 0.5)
        materials = [GlossMaterial("flat", 0.12, 0.25)]
    elif kind == "bump":
        height = gaussian_bumps(shape, dpi, [(0.5, 0.5)], [0.15 * extent], [0.12 * extent])
        u, v = xx / w, yy / h                             # under a smooth colour gradient
        albedo[..., 0], albedo[..., 1], albedo[..., 2] = 0.55 + 0.25 * u, 0.45 + 0.2 * v, 0.35 + 0.15 * (1 - u)
        materials = [GlossMaterial("photo paper", 0.12, 0.25)]
    elif kind == "bumps":
        n = 7
        centres = rng.uniform(0.15, 0.85, (n, 2))
        widths = rng.uniform(0.05, 0.12, n) * extent
        amps = rng.uniform(0.4, 1.0, n) * widths * rng.choice([-1, 1], n)
        height = gaussian_bumps(shape, dpi, centres, widths, amps)
        albedo[:] = (0.72, 0.62, 0.45)                    # uniform, as the paper's Figure 5 objects
        materials = [GlossMaterial("photo paper", 0.12, 0.25)]
    elif kind == "emboss":
        mask = _blocks_mask(rng, shape, 9, size // 12, size // 4)
        height = 0.06 * gaussian_filter(mask.astype(np.float64), 1.5)
        albedo[:] = (0.80, 0.74, 0.60)
        albedo *= (1.0 + 0.03 * _smooth_noise(rng, shape, 6.0))[..., None]
        materials = [GlossMaterial("card", 0.20, 0.10)]
    elif kind == "crumple":
        height = np.zeros(shape)
        for _ in range(9):
            a = rng.uniform(0, np.pi)
            d = (xx - rng.uniform(0, w)) * np.cos(a) + (yy - rng.uniform(0, h)) * np.sin(a)   # px
            slope = np.tan(np.radians(rng.uniform(4.0, 10.0))) * rng.choice([-1, 1])
            height += slope * pitch * np.sqrt(d * d + 4.0)                                  # a soft fold
        height = gaussian_filter(height, 1.0)
        height -= np.polyval(np.polyfit(xx.ravel(), height.ravel(), 1), xx)                # no overall tilt
        albedo[:] = (0.86, 0.86, 0.84)
        materials = [GlossMaterial("paper", 0.25, 0.06)]
    elif kind == "print":
        n = 6
        centres = rng.uniform(0.15, 0.85, (n, 2))
        widths = rng.uniform(0.08, 0.15, n) * extent
        amps = rng.uniform(0.2, 0.4, n) * widths * rng.choice([-1, 1], n)
        height = gaussian_bumps(shape, dpi, centres, widths, amps)
        ink = _blocks_mask(rng, shape, 10, size // 10, size // 3)
        labels[ink] = 1
        albedo[:] = (0.82, 0.80, 0.74)
        albedo[ink] = (0.10, 0.22, 0.55)
        materials = [GlossMaterial("matte paper", 0.30, 0.05), GlossMaterial("glossy ink", 0.08, 0.30)]
    elif kind == "gold":
        n = 40
        centres = rng.uniform(0.0, 1.0, (n, 2))
        widths = rng.uniform(0.02, 0.05, n) * extent
        amps = rng.uniform(0.15, 0.3, n) * widths * rng.choice([-1, 1], n)
        height = gaussian_bumps(shape, dpi, centres, widths, amps)
        albedo[:] = (0.30, 0.20, 0.05)
        materials = [GlossMaterial("gold foil", 0.22, 0.45)]
    else:  # fibre
        height = 0.012 * _fibres(rng, shape, 220, (size / 8, size / 3), 1.2)
        height += 0.004 * _smooth_noise(rng, shape, 3.0)
        albedo[:] = (0.88, 0.87, 0.82)
        albedo *= (1.0 - 0.06 * _fibres(rng, shape, 120, (size / 10, size / 4), 0.8))[..., None]
        materials = [GlossMaterial("fibre paper", 0.35, 0.03)]
    return SheetSpec(kind, height.astype(np.float32), np.clip(albedo, 0, 1).astype(np.float32), labels,
                     materials, float(dpi))


SHEET_KINDS = ("flat", "bump", "bumps", "emboss", "crumple", "print", "gold", "fibre")
#: albedo of the scanner lid's backing seen around a sheet (a dark matte lid).
BACKING_ALBEDO = (0.08, 0.08, 0.08)


def on_platen(spec, margin_px, thickness_mm=0.1, backing=BACKING_ALBEDO):
    """The sheet lying on the platen with ``margin_px`` of the lid's matte backing around it.

    The sheet stands ``thickness_mm`` above the backing, so its cut edges show (shading and
    cast shadows) — the features a rotate-and-rescan registration can use. The backing is one
    more material (matte: k = 0). ``extra["sheet_mask"]`` marks the sheet's pixels.
    """
    m = int(margin_px)
    if m <= 0:
        return spec
    inside = np.pad(np.ones(spec.height.shape, bool), m, constant_values=False)
    height = np.pad(spec.height + thickness_mm, m, constant_values=0.0)
    albedo = np.pad(spec.albedo, ((m, m), (m, m), (0, 0)))
    albedo[~inside] = backing
    labels = np.pad(spec.labels, m, constant_values=len(spec.materials))
    materials = [*spec.materials, GlossMaterial("lid backing", 0.5, 0.0)]
    return SheetSpec(spec.kind, height.astype(np.float32), albedo.astype(np.float32), labels.astype(np.int32),
                     materials, spec.dpi, spec.notes, {**spec.extra, "sheet_mask": inside, "margin_px": m})


# --------------------------------------------------------------------------- material parameters
def glossy_from_torrance_sparrow(sigma, k):
    """(roughness r, colour c) of a Cycles Glossy BSDF (Beckmann) whose lobe is k·exp(−α²/2σ²)/cos θ.

    Cycles' Beckmann lobe under a sun of strength π, seen along +z, is
    c·G·exp(−tan²α/a²)/(4a²·cos⁴α·cos θ) with a = r²; for small α (tan α ≈ α, cos α ≈ 1,
    G ≈ 1) that is eq. (1) with σ = a/√2 and k = c/(4a²) = c/(8σ²). The residual mismatch at
    large α is why the truth is measured (:func:`goniometric_fit`), not taken from this.
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    a = np.sqrt(2.0) * sigma
    return np.sqrt(a), 8.0 * sigma**2 * np.asarray(k, dtype=np.float64)


def _principled_params(sigma, k):
    try:
        from glossscan_core.microfacet import principled_from_torrance_sparrow
    except ImportError as exc:
        raise SimulatorError("the Principled variant needs glossscan_core.microfacet."
                             "principled_from_torrance_sparrow, which is not installed; "
                             "render with variant='glossy'") from exc
    return principled_from_torrance_sparrow(sigma, k)


# --------------------------------------------------------------------------- temporary scene
class _Scene:
    """A temporary Cycles scene; every datablock it creates is removed by :meth:`remove`."""

    def __init__(self, samples=16, seed=0, bounces=4):
        self.ids = []
        self.scene = self._own(bpy.data.scenes.new("glossscan_sim"))
        s = self.scene
        s.render.engine = "CYCLES"
        s.cycles.device = "CPU"
        s.cycles.samples = int(samples)
        s.cycles.use_adaptive_sampling = False
        s.cycles.use_denoising = False
        s.cycles.seed = int(seed)
        s.cycles.pixel_filter_type = "BOX"
        s.cycles.filter_width = 1.0                    # a scanner pixel integrates its own area
        s.cycles.max_bounces = bounces
        s.cycles.diffuse_bounces = min(bounces, 2)
        s.cycles.glossy_bounces = min(bounces, 2)
        s.cycles.transmission_bounces = 0
        s.cycles.transparent_max_bounces = 0
        s.cycles.volume_bounces = 0
        s.render.resolution_percentage = 100
        s.render.use_persistent_data = True          # keep the BVH while only the lights change
        s.render.image_settings.file_format = "OPEN_EXR"
        s.render.image_settings.color_depth = "32"
        s.render.image_settings.exr_codec = "NONE"
        s.view_settings.view_transform = "Standard"
        s.view_settings.look = "None"
        s.view_settings.exposure = 0.0
        s.view_settings.gamma = 1.0
        world = self._own(bpy.data.worlds.new("glossscan_sim_black"))
        background = world.node_tree.nodes.get("Background")
        background.inputs["Strength"].default_value = 0.0    # a new world is not black (docs/conventions.md, Blender facts)
        background.inputs["Color"].default_value = (0, 0, 0, 1)
        s.world = world
        cam = self._own(bpy.data.cameras.new("glossscan_sim_camera"))
        cam.type = "ORTHO"
        cam.clip_start, cam.clip_end = 1e-4, 100.0
        self.camera = self._link(self._own(bpy.data.objects.new("glossscan_sim_camera", cam)))
        s.camera = self.camera
        self.tmp = tempfile.TemporaryDirectory(prefix="glossscan-sim-")
        self.lights = []

    def _own(self, idblock):
        self.ids.append(idblock)
        return idblock

    def _link(self, obj):
        self.scene.collection.objects.link(obj)
        return obj

    def frame(self, width, height, pitch, centre=(0.0, 0.0)):
        """Orthographic camera along −z over a ``width``×``height`` px sheet of ``pitch`` (scene units)."""
        r = self.scene.render
        r.resolution_x, r.resolution_y = int(width), int(height)
        self.camera.data.ortho_scale = max(width, height) * pitch
        self.camera.location = (centre[0], centre[1], 1.0)
        self.camera.rotation_euler = (0.0, 0.0, 0.0)

    def sun(self, direction, strength=SUN_STRENGTH):
        """A sun shining from the unit ``direction`` (sheet frame, toward the light); replaces other lights."""
        self.clear_lights()
        data = self._own(bpy.data.lights.new("glossscan_sim_sun", "SUN"))
        data.energy = float(strength)
        data.angle = 0.0
        obj = self._link(self._own(bpy.data.objects.new("glossscan_sim_sun", data)))
        obj.rotation_euler = Vector(direction).to_track_quat("Z", "Y").to_euler()
        self.lights.append(obj)
        return obj

    def line_lamp(self, direction, distance, length, width, power):
        """A rectangular area light (long along x) at ``distance`` along ``direction``, facing the origin."""
        self.clear_lights()
        data = self._own(bpy.data.lights.new("glossscan_sim_lamp", "AREA"))
        data.shape = "RECTANGLE"
        data.size, data.size_y = float(length), float(width)
        data.energy = float(power)
        obj = self._link(self._own(bpy.data.objects.new("glossscan_sim_lamp", data)))
        obj.rotation_euler = Vector(direction).to_track_quat("Z", "Y").to_euler()   # area lights emit along −z
        self.lights.append(obj)
        return obj

    def clear_lights(self):
        for obj in self.lights:
            self.scene.collection.objects.unlink(obj)
        self.lights = []

    def render(self, border=None):
        """Render to a float array (H, W, 3) in scene-linear units, row 0 = top."""
        r = self.scene.render
        r.use_border = border is not None
        r.use_crop_to_border = False
        if border is not None:
            r.border_min_x, r.border_max_x, r.border_min_y, r.border_max_y = border
        r.filepath = str(Path(self.tmp.name) / "render.exr")
        with _quiet_stdout(bpy.app.background):
            bpy.ops.render.render(write_still=True, scene=self.scene.name)
        image, _ = read_exr(r.filepath)
        return np.ascontiguousarray(image[..., :3])

    def image(self, name, array):
        """A float Non-Color image from top-down (H, W, C≤4) data (Blender rows are bottom-up)."""
        array = np.asarray(array, np.float32)
        if array.ndim == 2:
            array = array[..., None]
        h, w, c = array.shape
        img = self._own(bpy.data.images.new(name, w, h, alpha=False, float_buffer=True))
        img.colorspace_settings.name = "Non-Color"      # before the pixels (docs/conventions.md, Blender facts)
        rgba = np.ones((h, w, 4), np.float32)
        rgba[..., :c] = array[::-1]
        if c == 1:
            rgba[..., 1:3] = array[::-1]
        img.pixels.foreach_set(rgba.ravel())
        img.pack()
        return img

    def remove(self):
        """Remove the scene and every datablock made for it, newest first."""
        for idblock in reversed(self.ids):
            collection = {bpy.types.Scene: bpy.data.scenes, bpy.types.World: bpy.data.worlds,
                          bpy.types.Object: bpy.data.objects, bpy.types.Mesh: bpy.data.meshes,
                          bpy.types.Material: bpy.data.materials, bpy.types.Image: bpy.data.images,
                          bpy.types.Camera: bpy.data.cameras}
            try:
                for kind, coll in collection.items():
                    if isinstance(idblock, kind):
                        coll.remove(idblock)
                        break
                else:
                    if isinstance(idblock, bpy.types.Light):
                        bpy.data.lights.remove(idblock)
            except ReferenceError:
                pass                                    # already gone with its owner
        self.ids = []
        self.tmp.cleanup()


@contextmanager
def _quiet_stdout(enabled):
    """Send the renderer's per-tile progress lines (C-level stdout) to /dev/null while rendering."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


@contextmanager
def temporary_scene(samples=16, seed=0, bounces=4):
    """A :class:`_Scene` removed on exit, whatever happens."""
    sc = _Scene(samples, seed, bounces)
    try:
        yield sc
    finally:
        sc.remove()


#: pixels of edge-padded rim around the sheet mesh (covers camera shifts below RIM_PX − ½ px).
RIM_PX = 3


def _sheet_mesh(sc, spec, pitch_m):
    """The sheet as a grid mesh with one vertex per pixel centre and a RIM_PX rim, UVs on texel centres."""
    h, w = spec.height.shape
    zpad = np.pad(spec.height.astype(np.float64), RIM_PX, mode="edge") * 1e-3          # m
    npad = np.pad(normals_from_height(spec.height, spec.dpi), ((RIM_PX, RIM_PX), (RIM_PX, RIM_PX), (0, 0)), mode="edge")
    rows, cols = np.mgrid[-RIM_PX:h + RIM_PX, -RIM_PX:w + RIM_PX]
    x = (cols + 0.5 - w / 2) * pitch_m
    y = (h / 2 - rows - 0.5) * pitch_m
    verts = np.stack([x, y, zpad], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(verts.shape[0]).reshape(h + 2 * RIM_PX, w + 2 * RIM_PX)
    # counter-clockwise seen from +z: (r, c) → (r+1, c) → (r+1, c+1) → (r, c+1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    mesh = sc._own(bpy.data.meshes.new(f"glossscan_sim_{spec.kind}"))
    mesh.vertices.add(len(verts))
    mesh.vertices.foreach_set("co", verts.ravel())
    mesh.loops.add(quads.size)
    mesh.loops.foreach_set("vertex_index", quads.ravel().astype(np.int32))
    mesh.polygons.add(len(quads))
    mesh.polygons.foreach_set("loop_start", np.arange(0, quads.size, 4, dtype=np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(len(quads), bool))
    uv = mesh.uv_layers.new(name="UVMap")
    u = (cols + 0.5) / w
    v = 1.0 - (rows + 0.5) / h
    uv_vert = np.stack([u, v], -1).reshape(-1, 2)
    uv.data.foreach_set("uv", uv_vert[quads.ravel()].astype(np.float32).ravel())
    mesh.update()
    mesh.normals_split_custom_set_from_vertices(npad.reshape(-1, 3).astype(np.float64).tolist())
    return mesh


def _material(sc, spec, variant, name="glossscan_sim_material"):
    """The sheet's material: per-pixel albedo and gloss as images (closest texel) into the BSDFs."""
    if variant not in MATERIAL_VARIANTS:
        raise SimulatorError(f"unknown material variant {variant!r}; choose one of {', '.join(MATERIAL_VARIANTS)}")
    sig = np.array([m.sigma for m in spec.materials])[spec.labels]
    kk = np.array([m.k for m in spec.materials])[spec.labels]
    mat = sc._own(bpy.data.materials.new(name))
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = "UVMap"

    def texture(label, array):
        node = nt.nodes.new("ShaderNodeTexImage")
        node.image = sc.image(f"glossscan_sim_{label}", array)
        node.interpolation = "Closest"
        node.extension = "EXTEND"
        nt.links.new(uv.outputs["UV"], node.inputs["Vector"])
        return node

    if variant == "glossy":
        albedo = texture("albedo", spec.albedo)
        rough, colour = glossy_from_torrance_sparrow(sig, kk)
        diffuse = nt.nodes.new("ShaderNodeBsdfDiffuse")
        diffuse.inputs["Roughness"].default_value = 0.0
        nt.links.new(albedo.outputs["Color"], diffuse.inputs["Color"])
        glossy = nt.nodes.new("ShaderNodeBsdfGlossy")
        glossy.distribution = "BECKMANN"
        nt.links.new(texture("roughness", rough).outputs["Color"], glossy.inputs["Roughness"])
        nt.links.new(texture("gloss_colour", colour).outputs["Color"], glossy.inputs["Color"])
        add = nt.nodes.new("ShaderNodeAddShader")
        nt.links.new(diffuse.outputs["BSDF"], add.inputs[0])
        nt.links.new(glossy.outputs["BSDF"], add.inputs[1])
        nt.links.new(add.outputs["Shader"], out.inputs["Surface"])
    else:
        rough, level = _principled_params(sig, kk)
        from glossscan_core.microfacet import base_color_from_albedo
        albedo = texture("base_color", base_color_from_albedo(spec.albedo, level))   # undoes the layer's dimming
        bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
        bsdf.distribution = "GGX"
        nt.links.new(albedo.outputs["Color"], bsdf.inputs["Base Color"])
        nt.links.new(texture("roughness", np.asarray(rough, np.float32)).outputs["Color"], bsdf.inputs["Roughness"])
        nt.links.new(texture("specular_level", np.asarray(level, np.float32)).outputs["Color"],
                     bsdf.inputs["Specular IOR Level"])
        nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return mat


def add_sheet(sc, spec, variant="glossy", pitch_m=None):
    """Link the sheet object (mesh + material) into the temporary scene; returns the object."""
    pitch_m = pitch_m or 25.4e-3 / spec.dpi
    mesh = _sheet_mesh(sc, spec, pitch_m)
    mesh.materials.append(_material(sc, spec, variant))
    return sc._link(sc._own(bpy.data.objects.new(f"glossscan_sim_{spec.kind}", mesh)))


# --------------------------------------------------------------------------- goniometric truth
def goniometric_fit(material, albedo=(0.5, 0.5, 0.5), variant="glossy", samples=4, patch=8, seed=0):
    """σ, k (and the effective albedo) of ``material`` measured as the paper's ground truth (§6).

    A flat patch of the material is rendered under a sun at −40°…40° in 5° steps in the y–z
    plane, seen from +z, once with its albedo and once with albedo 0. The second render is the
    specular component alone (the lobe does not depend on the base colour, in both variants);
    it is fitted with eq. (5), then refined in the intensity domain, by
    ``glossscan_core.gloss.fit_region`` (α = θ_l/2, θ = 0 on a flat patch). The difference of the
    two renders divided by cos θ_l is the effective albedo (mean over the angles; its spread is
    reported). Returns a dict with σ, k (refined), the paper's line-fit σ, k, the effective
    albedo, the angles and the measured specular values, and ``check``: at GONIO_CHECK_DEG,
    outside the fit, the rendered lobe, eq. (1) with the fitted σ, k, and their ratio.
    """
    def patch_spec(rgb):
        return SheetSpec("flat", np.zeros((patch, patch), np.float32),
                         np.broadcast_to(np.asarray(rgb, np.float32), (patch, patch, 3)).copy(),
                         np.zeros((patch, patch), np.int32), [material], 300.0)
    angles = np.radians(np.asarray(GONIO_ANGLES_DEG + GONIO_CHECK_DEG, dtype=np.float64))
    renders = []
    for rgb in (albedo, (0.0, 0.0, 0.0)):
        values = []
        with temporary_scene(samples, seed) as sc:
            add_sheet(sc, patch_spec(rgb), variant)
            sc.frame(patch, patch, 25.4e-3 / 300.0)
            for a in angles:
                sc.sun((0.0, -math.sin(a), math.cos(a)))
                values.append(sc.render().reshape(-1, 3))
        renders.append(np.stack(values).astype(np.float64))       # (angles, pixels, 3)
    fitted = len(GONIO_ANGLES_DEG)
    (full, black), check = (r[:fitted] for r in renders), renders[1][fitted:].mean(axis=(1, 2))
    angles = angles[:fitted]
    specular = black.mean(axis=2)                                   # (angles, pixels), white lobe
    alpha = np.broadcast_to((np.abs(angles) / 2.0)[:, None], specular.shape)   # flat: α = θ_l / 2
    noise = max(float(specular.std(axis=1).max()), 1e-5)
    fit = fit_region(specular.ravel(), alpha.ravel(), np.ones(alpha.size), noise, 3 * noise)
    rho = ((full - black) / np.cos(angles)[:, None, None]).mean(axis=1)          # (angles, 3)
    return {"material": material.name, "variant": variant, "sigma": fit.sigma, "k": fit.k,
            "sigma_linear": fit.sigma_linear, "k_linear": fit.k_linear, "matte": fit.matte,
            "sigma_design": material.sigma, "k_design": material.k,
            "albedo_set": [float(v) for v in albedo], "albedo_effective": [float(v) for v in rho.mean(axis=0)],
            "albedo_effective_spread": [float(v) for v in rho.max(axis=0) - rho.min(axis=0)],
            "angles_deg": list(GONIO_ANGLES_DEG),
            "specular": [float(v) for v in specular.mean(axis=1)],
            "check": [{"angle_deg": a, "rendered": float(v), "model": float(m), "ratio": float(v / m) if m > 0 else None}
                      for a, v, m in ((a, v, 0.0 if fit.matte else
                                       fit.k * math.exp(-math.radians(a / 2) ** 2 / (2 * fit.sigma**2)))
                                      for a, v in zip(GONIO_CHECK_DEG, check))]}


# --------------------------------------------------------------------------- the scanner
def scanner_passes(geometry):
    """[(role, direction in the scanner frame (3,), name, rotation_deg)] of a scanner geometry.

    ``geometry`` ∈ ALL_GEOMETRIES: the three of the paper's Figure 1 (as in
    ``glossscan_core.synthetic.GEOMETRIES``) and rotate-and-rescan (the 45° lamp with the sheet
    turned by ROTATIONS_DEG, plus the reflector).
    """
    if geometry == "rotate-and-rescan":
        lamp = direction_from_angles(45.0, -90.0)
        out = [("diffuse", lamp, f"lamp 45°, sheet turned {r}°", r) for r in ROTATIONS_DEG]
        out.append(("specular", direction_from_angles(90.0 - REFLECTOR_DELTA_DEG, -90.0), "reflector 0−δ°", 0))
        return out
    if geometry not in GEOMETRIES:
        raise SimulatorError(f"unknown scanner geometry {geometry!r}; choose one of {', '.join(ALL_GEOMETRIES)}")
    return [(role, direction_from_angles(e, a), name, 0) for role, e, a, name in GEOMETRIES[geometry]]


def sheet_direction(direction, rotation_deg):
    """A scanner-frame light direction in the frame of a sheet turned by ``rotation_deg`` (R_z(−rot)·s)."""
    a = math.radians(-rotation_deg)
    c, s = round(math.cos(a)), round(math.sin(a))
    x, y, z = direction
    return np.array([c * x - s * y, s * x + c * y, z])


def _render_line_lamp(sc, direction, shape, pitch_m, band_rows, distance_mm, length_mm, width_mm):
    """A pass under a linear lamp parallel to x moved like a carriage: rendered in bands of rows,
    the lamp kept at the same place relative to each band's centre line."""
    h, w = shape
    out = np.zeros((h, w, 3), np.float32)
    d = np.asarray(direction, dtype=np.float64)
    for start in range(0, h, band_rows):
        stop = min(start + band_rows, h)
        y_centre = (h / 2 - (start + stop) / 2) * pitch_m
        lamp = sc.line_lamp(d, 0, length_mm * 1e-3, width_mm * 1e-3, 1.0)
        lamp.location = Vector((0.0, y_centre, 0.0)) + Vector(d) * distance_mm * 1e-3
        # the area light's power is set so that a surface facing it at the centre line gets the
        # irradiance of a sun of strength π (a white reference calibrates the rest)
        lamp.data.energy = _area_power(distance_mm * 1e-3, length_mm * 1e-3, width_mm * 1e-3)
        band = sc.render(border=(0.0, 1.0, 1.0 - stop / h, 1.0 - start / h))
        out[start:stop] = band[start:stop]
    sc.clear_lights()
    return out


def _area_power(distance, length, width):
    """Watts of a Lambertian rectangular emitter (length × width) that give π W/m² on its axis at ``distance``.

    Radiance L = P/(π·A); a thin strip of half-length a seen face-on from its centre line gives
    E = L·w·∫ d²/(d² + x²)² dx = L·w·(a/(d² + a²) + atan(a/d)/d) (→ L·w·π/(2d) for a long lamp).
    """
    a = length / 2.0
    view = width * (a / (distance**2 + a**2) + math.atan(a / distance) / distance)
    return math.pi * (length * width) * SUN_STRENGTH / max(view, 1e-12)


def _quantise(values, bit_depth, exposure, read_noise, shot_noise, rng):
    """Scanner codes: round(clip(exposure·v + noise)·(2^bits − 1)), the noise model of
    ``glossscan_core.synthetic.simulate_scan`` (variance read_noise² + shot_noise·exposure·v)."""
    top = (1 << bit_depth) - 1
    v = exposure * np.maximum(values, 0.0)
    noisy = v + rng.standard_normal(v.shape).astype(np.float32) * np.sqrt(read_noise**2 + shot_noise * v)
    return np.round(np.clip(noisy, 0.0, 1.0) * top).astype(np.uint16 if bit_depth == 16 else np.uint8)


def render_session(out_dir, sheet="print", geometry="three-light", size=256, dpi=300, samples=16, bit_depth=16,
                   seed=0, **options):
    """Render a simulated scan of a synthetic sheet in Cycles; write a session folder; return its path.

    sheet: a kind in SHEET_KINDS or a :class:`SheetSpec`; geometry: one of ALL_GEOMETRIES.
    Options: ``variant`` ("glossy" | "principled"), ``exposure`` (0.5), ``read_noise`` (3e-4),
    ``shot_noise`` (2e-5), ``lamp`` ("directional" | "linear"), for the linear lamp
    ``lamp_distance_mm`` (20), ``lamp_length_mm`` (300), ``lamp_width_mm`` (3), ``band_rows`` (16);
    ``bounces`` (4); ``margin_px`` (0: the sheet fills the frame; else it lies on the lid's dark
    backing with this margin, see :func:`on_platen`, and truth/sheet_mask.exr marks it);
    ``rescan_shift_px`` (0; else each turned pass of rotate-and-rescan is placed off by a random
    shift of up to this many pixels per axis, as a sheet put back by hand; recorded in
    metadata.simulated_shift_px); ``gonio`` (material name → :func:`goniometric_fit` result, reused).
    The folder gets pass_NN.png (+ white_NN.png for the linear lamp), session.json, and truth/
    with albedo, normal, height (mm), roughness (σ, rad), specular (k) EXRs and gonio.json.
    """
    if bit_depth not in (8, 16):
        raise SimulatorError(f"bit_depth must be 8 or 16, not {bit_depth!r}")
    variant = options.pop("variant", "glossy")
    exposure = float(options.pop("exposure", 0.5))
    read_noise = float(options.pop("read_noise", 3e-4))
    shot_noise = float(options.pop("shot_noise", 2e-5))
    lamp = options.pop("lamp", "directional")
    lamp_distance = float(options.pop("lamp_distance_mm", 20.0))
    lamp_length = float(options.pop("lamp_length_mm", 300.0))
    lamp_width = float(options.pop("lamp_width_mm", 3.0))
    band_rows = int(options.pop("band_rows", 16))
    bounces = int(options.pop("bounces", 4))
    shift_px = float(options.pop("rescan_shift_px", 0.0))
    margin = int(options.pop("margin_px", 0))
    if not 0.0 <= shift_px <= RIM_PX - 0.5:
        raise SimulatorError(f"rescan_shift_px must be within [0, {RIM_PX - 0.5}], not {shift_px}")
    gonio = dict(options.pop("gonio", None) or {})
    if options:
        raise SimulatorError(f"unknown option(s) {', '.join(sorted(options))} for render_session")
    if lamp not in ("directional", "linear"):
        raise SimulatorError(f"lamp must be 'directional' or 'linear', not {lamp!r}")
    passes = scanner_passes(geometry)
    spec = sheet if isinstance(sheet, SheetSpec) else make_sheet(sheet, size, dpi, seed)
    spec = on_platen(spec, margin)
    h, w = spec.height.shape
    if geometry == "rotate-and-rescan" and h != w:
        raise SimulatorError("rotate-and-rescan needs a square sheet here (passes turned by 90° swap its sides)")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise SimulatorError(f"{out} exists and is not empty; choose another folder")
    out.mkdir(parents=True, exist_ok=True)

    # truth: σ, k per material measured goniometrically (paper §6); albedo as effective albedo
    for m in spec.materials:
        if m.k == 0.0:                                   # matte: nothing to measure
            gonio.setdefault(m.name, {"material": m.name, "variant": variant, "sigma": MATTE_SIGMA, "k": 0.0,
                                      "sigma_linear": float("nan"), "k_linear": float("nan"), "matte": True,
                                      "sigma_design": m.sigma, "k_design": 0.0,
                                      "albedo_set": [1.0, 1.0, 1.0], "albedo_effective": [1.0, 1.0, 1.0]})
        if m.name not in gonio:
            region = spec.labels == spec.materials.index(m)
            gonio[m.name] = goniometric_fit(m, spec.albedo[region].mean(axis=0), variant, seed=seed)
    table = [gonio[m.name] for m in spec.materials]
    sigma = np.array([g["sigma"] for g in table], np.float32)[spec.labels]
    kmap = np.array([g["k"] for g in table], np.float32)[spec.labels]
    gain = np.array([np.asarray(g["albedo_effective"]) / np.maximum(g["albedo_set"], 1e-6) for g in table],
                    np.float32)[spec.labels]
    truth = SheetMaps(np.clip(spec.albedo * gain, 0, None).astype(np.float32),
                      normals_from_height(spec.height, spec.dpi), spec.height, sigma, kmap, spec.dpi)

    rng = np.random.default_rng(seed)
    pitch_m = 25.4e-3 / spec.dpi
    entries, shifts = [], {}
    with temporary_scene(samples, seed, bounces) as sc:
        sheet_obj = add_sheet(sc, spec, variant, pitch_m)
        sc.frame(w, h, pitch_m)
        white_spec = None
        for i, (role, direction, name, rotation) in enumerate(passes, start=1):
            s_sheet = sheet_direction(direction, rotation)
            # a sheet put back on the platen lands a little off: a random shift per turned pass
            shift = rng.uniform(-shift_px, shift_px, 2) if rotation and shift_px else np.zeros(2)
            # the content moves by +shift (columns, rows) in the unturned image: the camera the other way
            sc.frame(w, h, pitch_m, centre=(-shift[0] * pitch_m, shift[1] * pitch_m))
            if lamp == "linear" and role == "diffuse":
                image = _render_line_lamp(sc, s_sheet, (h, w), pitch_m, band_rows, lamp_distance, lamp_length,
                                          lamp_width)
            else:
                sc.sun(s_sheet)
                image = sc.render()
            entry = {"file": f"pass_{i:02d}.png", "role": role,
                     "light": {"direction": [round(float(c), 9) for c in direction], "name": name,
                               "intensity": exposure}}
            if lamp == "linear" and role == "diffuse":
                # the white reference under the same moving lamp: a flat sheet of reflectance 0.9
                if white_spec is None:
                    white_spec = SheetSpec("white", np.zeros((h, w), np.float32),
                                           np.full((h, w, 3), WHITE_REFLECTANCE, np.float32),
                                           np.zeros((h, w), np.int32), [GlossMaterial("white", 0.5, 0.0)],
                                           spec.dpi)
                sheet_obj.hide_render = True
                white_obj = add_sheet(sc, white_spec, "glossy", pitch_m)
                white = _render_line_lamp(sc, s_sheet, (h, w), pitch_m, band_rows, lamp_distance, lamp_length,
                                          lamp_width)
                sc.scene.collection.objects.unlink(white_obj)
                sheet_obj.hide_render = False
                white_codes = _quantise(np.rot90(white, rotation // 90), bit_depth, exposure, read_noise,
                                        shot_noise, rng)
                atomic_write_bytes(out / f"white_{i:02d}.png", imagecodecs.png_encode(white_codes, level=3))
                entry["white"] = f"white_{i:02d}.png"
            if rotation:
                entry["rotation_deg"] = rotation
            if shift.any():
                # displacement of the sheet's content (columns, rows) in the pass turned back by rotation_deg
                shifts[entry["file"]] = [round(float(v), 4) for v in shift]
            codes = _quantise(np.rot90(image, rotation // 90), bit_depth, exposure, read_noise, shot_noise, rng)
            atomic_write_bytes(out / entry["file"], imagecodecs.png_encode(np.ascontiguousarray(codes), level=3))
            entries.append(entry)
    write_truth(truth, out / "truth")
    if "sheet_mask" in spec.extra:
        write_exr(out / "truth" / "sheet_mask.exr", spec.extra["sheet_mask"].astype(np.float32),
                  attributes={"glossscan:meaning": "1 on the sheet, 0 on the lid's backing around it"})
    atomic_write_text(out / "truth" / "gonio.json", json.dumps(table, indent=2) + "\n")
    document = session_document(spec.dpi,
                                device={"backend": "cycles simulator", "geometry": geometry, "bit_depth": bit_depth,
                                        "lamp": lamp, "variant": variant, "samples": samples},
                                passes=entries,
                                metadata={"seed": seed, "sheet": spec.kind, "margin_px": margin, "truth": "truth/",
                                          "simulated_shift_px": shifts,
                                          "materials": [{"name": m.name, "sigma_design": m.sigma, "k_design": m.k}
                                                        for m in spec.materials]})
    if lamp == "linear":
        document["white_reflectance"] = WHITE_REFLECTANCE
        for e in entries:
            if "white" in e:
                del e["light"]["intensity"]
    write_session(out, document)
    return out


#: reflectance of the simulated white reference (linear lamp).
WHITE_REFLECTANCE = 0.9
