"""The sheet: a plane of the scan's true size with a Principled material built from a map set.

Usable without registering the add-on (``from blender_addon.material import build_sheet``
with the repository root on sys.path), and from the installed extension, where
glossscan_core comes from the bundled wheel.

Node graph (rebuilt from scratch on every call)::

    base_color  (Linear Rec.709) ──────────────────────────► Base Color
    normal_map  (Non-Color) ──► Normal Map (tangent, UVMap) ─► Normal        Principled BSDF (GGX)
    roughness   (Non-Color) ───────────────────────────────► Roughness          ──► Material Output
    specular    (Non-Color) ───────────────────────────────► Specular IOR Level
    height      (Non-Color) ──► Displacement (mm → m) ──────────────────────────► Displacement (optional)

The images are derived from the map set by :mod:`glossscan_core.microfacet` (σ, k → roughness,
Specular IOR Level; albedo → Base Color that undoes the specular layer's dimming) and the
normal is encoded 0.5·n + 0.5 (docs/conventions.md), written as float EXR into ``MAPS/principled/`` so
that Blender's own glTF exporter finds plain image → socket links.
"""
import math
from pathlib import Path

import bpy
import numpy as np

#: folder (inside the map set) that receives the derived Principled images.
DERIVED_DIR = "principled"
#: custom property on the object and material: the map folder they were built from.
PROP_MAPS = "glossscan_maps"
#: per texture: (derived file, colour space, Principled input or None).
TEXTURES = {
    "base_color": ("base_color.exr", "Linear Rec.709", "Base Color"),
    "normal": ("normal_map.exr", "Non-Color", None),
    "roughness": ("roughness.exr", "Non-Color", "Roughness"),
    "specular": ("specular_ior_level.exr", "Non-Color", "Specular IOR Level"),
    "height": ("height_mm.exr", "Non-Color", None),
}


class SheetError(Exception):
    """A map folder cannot be made into a sheet (the message says why and what to do)."""


def _core():
    try:
        from glossscan_core import errors, imageio, maps, microfacet
    except ImportError as exc:  # pragma: no cover - only without the bundled wheels
        raise SheetError(f"glossscan_core is not importable ({exc}); install the GlossScan extension "
                         "zip for this platform, which bundles it") from exc
    return errors, imageio, maps, microfacet


def read_report(maps_dir):
    """(report dict, width px, height px, dpi) of a ``glossscan reconstruct`` output folder."""
    errors, _, maps, _ = _core()
    path = Path(maps_dir) / maps.REPORT_FILE
    try:
        report = maps.read_report(maps_dir)
    except errors.GlossScanError as exc:
        raise SheetError(str(exc)) from exc
    if report is None:
        raise SheetError(f"{path} not found: choose a folder written by 'glossscan reconstruct'")
    try:
        width, height = (int(v) for v in report["size_px"])
        dpi = float(report["dpi"])
    except (ValueError, KeyError, TypeError) as exc:
        raise SheetError(f"{path}: no valid size_px and dpi ({exc}); reconstruct the session again") from exc
    if width <= 0 or height <= 0 or not dpi > 0:
        raise SheetError(f"{path}: size_px {report['size_px']} and dpi {dpi} must be positive")
    return report, width, height, dpi


def sheet_size_m(width_px, height_px, dpi):
    """Physical size (width, height) in metres: pixels / dpi · 25.4 mm (docs/conventions.md)."""
    return width_px / dpi * 0.0254, height_px / dpi * 0.0254


def derive_images(maps_dir):
    """Write the Principled images of a map set into ``maps_dir/principled``; returns their paths."""
    errors, imageio, maps, microfacet = _core()
    maps_dir = Path(maps_dir)
    try:
        m = maps.MapSet.read(maps_dir, ("albedo", "normal", "height", "sigma", "k"))
    except errors.GlossScanError as exc:   # the message says what to do
        raise SheetError(str(exc)) from exc
    albedo, normal, sigma, k, height = m.albedo, m.normal, m.sigma, m.k, m.height
    albedo = albedo[..., :3] if albedo.shape[-1] >= 3 else np.repeat(albedo[..., :1], 3, -1)
    if sigma is None:
        roughness = np.ones(albedo.shape[:2], np.float32)
        level = np.zeros(albedo.shape[:2], np.float32)
    else:
        roughness, level = microfacet.principled_from_torrance_sparrow(sigma, k)
    out = maps_dir / DERIVED_DIR
    out.mkdir(exist_ok=True)
    grey = lambda x: np.repeat(np.asarray(x, np.float32)[..., None], 3, -1)  # noqa: E731
    arrays = {"base_color": microfacet.base_color_from_albedo(albedo, level),
              "normal": 0.5 * normal + 0.5, "roughness": grey(roughness), "specular": grey(level)}
    if height is not None:
        arrays["height"] = grey(height)
    paths = {}
    for key, array in arrays.items():
        paths[key] = out / TEXTURES[key][0]
        imageio.write_exr(paths[key], array, attributes={"glossscan:derived_from": str(maps_dir)})
    return paths


def _plane_mesh(name, width, height):
    mesh = bpy.data.meshes.new(name)
    w, h = width / 2, height / 2
    mesh.from_pydata([(-w, -h, 0.0), (w, -h, 0.0), (w, h, 0.0), (-w, h, 0.0)], [], [(0, 1, 2, 3)])
    uv = mesh.uv_layers.new(name="UVMap")
    for loop, co in zip(uv.data, [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]):
        loop.uv = co
    mesh.update()
    return mesh


def _load_image(name, path, colorspace, pack):
    old = bpy.data.images.get(name)
    if old is not None:
        bpy.data.images.remove(old)
    image = bpy.data.images.load(str(path), check_existing=False)
    image.name = name
    image.colorspace_settings.name = colorspace
    if pack:
        image.pack()
    return image


def _build_nodes(material, images, displacement):
    tree = material.node_tree
    tree.nodes.clear()
    nodes, links = tree.nodes, tree.links
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (600, 0)
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.location = (250, 0)
    bsdf.distribution = "GGX"          # the distribution glossscan_core.microfacet was fitted for
    bsdf.inputs["Metallic"].default_value = 0.0
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    y = 300
    for key, image in images.items():
        tex = nodes.new("ShaderNodeTexImage")
        tex.name = tex.label = key
        tex.image = image
        tex.extension = "EXTEND"    # a sheet does not tile: REPEAT blends the far edge into the border texels
        tex.location = (-500, y)
        y -= 280
        socket = TEXTURES[key][2]
        if socket:
            links.new(tex.outputs["Color"], bsdf.inputs[socket])
        elif key == "normal":
            nmap = nodes.new("ShaderNodeNormalMap")
            # displaced, the tangent frame follows the displaced surface and a tangent-space map
            # would tilt the normals twice (measured: relit truth 20 dB against 40 dB); the maps'
            # sheet frame is the plane's object frame (docs/conventions.md), so object space is exact
            nmap.space = "OBJECT" if displacement and "height" in images else "TANGENT"
            nmap.uv_map = "UVMap"
            nmap.location = (-150, tex.location.y)
            links.new(tex.outputs["Color"], nmap.inputs["Color"])
            links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])
        elif key == "height" and displacement:
            disp = nodes.new("ShaderNodeDisplacement")
            disp.location = (250, -450)
            disp.inputs["Midlevel"].default_value = 0.0
            disp.inputs["Scale"].default_value = 0.001          # height.exr is in mm, Blender in m
            links.new(tex.outputs["Color"], disp.inputs["Height"])
            links.new(disp.outputs["Displacement"], out.inputs["Displacement"])
    method = "BOTH" if displacement and "height" in images else "BUMP"
    if hasattr(material, "displacement_method"):        # Blender ≥ 4.1
        material.displacement_method = method
    else:
        material.cycles.displacement_method = method
    return bsdf


#: most Simple-subdivision levels of a displaced sheet: 4^10 ≈ 1 M faces (an A4 scan at 600 dpi
#: would need 13 for one face per pixel; Blender then holds ~70 M faces)
MAX_SUBDIVISION_LEVELS = 10


def build_sheet(maps_dir, *, scene=None, name=None, pack_images=False, displacement=False, subdivision_levels=None):
    """A plane of the sheet's true size carrying its GlossScan material; returns the object.

    ``maps_dir``: a ``glossscan reconstruct`` output folder (report.json with size_px and dpi,
    albedo/normal/roughness/specular/height EXRs). The plane is width_px/dpi·25.4 mm by
    height_px/dpi·25.4 mm (in metres, Blender units), centred at the origin facing +Z, UVs
    (0, 0)–(1, 1) with image row 0 at the top (+Y). Calling again with the same ``name``
    rebuilds the same object, mesh, material and images in place (nothing duplicated).
    ``pack_images`` packs the EXRs into the .blend; ``displacement`` adds the height map
    through a Displacement node (Cycles displacement and bump) and a Simple subdivision of
    ``subdivision_levels`` (2^levels faces a side; default: one face per pixel, ⌈log2⌉ of the
    longer side, at most MAX_SUBDIVISION_LEVELS), and reads the normal map in object space (the
    plane's frame is the sheet frame).
    """
    maps_dir = Path(maps_dir).resolve()
    scene = scene or bpy.context.scene
    report, width_px, height_px, dpi = read_report(maps_dir)
    name = name or f"GlossScan {maps_dir.name}"
    paths = derive_images(maps_dir)
    width_m, height_m = sheet_size_m(width_px, height_px, dpi)

    obj = bpy.data.objects.get(name)
    if obj is not None and obj.type != "MESH":
        raise SheetError(f"an object named {name!r} exists and is not a mesh: rename it or choose another name")
    old_mesh = obj.data if obj is not None else None
    mesh = _plane_mesh(name, width_m, height_m)
    if obj is None:
        obj = bpy.data.objects.new(name, mesh)
    else:
        obj.data = mesh
    if old_mesh is not None and old_mesh.users == 0:
        bpy.data.meshes.remove(old_mesh)
    mesh.name = name
    if obj.name not in scene.collection.all_objects:
        scene.collection.objects.link(obj)

    material = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    images = {key: _load_image(f"{name} {key}", path, TEXTURES[key][1], pack_images)
              for key, path in paths.items()}
    _build_nodes(material, images, displacement)
    mesh.materials.clear()
    mesh.materials.append(material)

    for mod in [m for m in obj.modifiers if m.name == "GlossScan displacement"]:
        obj.modifiers.remove(mod)
    if displacement and "height" in images:
        mod = obj.modifiers.new("GlossScan displacement", "SUBSURF")
        mod.subdivision_type = "SIMPLE"
        if subdivision_levels is None:
            subdivision_levels = min(MAX_SUBDIVISION_LEVELS, math.ceil(math.log2(max(width_px, height_px, 2))))
        mod.levels = mod.render_levels = int(subdivision_levels)
    obj[PROP_MAPS] = material[PROP_MAPS] = str(maps_dir)
    obj["glossscan_size_mm"] = [width_m * 1000.0, height_m * 1000.0]
    obj["glossscan_dpi"] = dpi
    return obj


def rebake_base_color(obj, illuminant="", adaptation=None):
    """Re-bake the sheet's Base Color for ``illuminant``; returns the light colour (r, g, b).

    ``illuminant``: "" for the albedo as reconstructed (light white), else a name that
    ``glossscan illuminants`` lists (A, D50, D65, FL11, LED-B3, …) or the path of a CSV spectral
    power distribution; ``adaptation`` a chromatic adaptation transform (e.g. "CAT02") or None.
    The albedo under the illuminant comes from
    :func:`glossscan_core.colorimetry.relight.albedo_under_illuminant` (the spectral map when the folder has
    one, else the characterised RGB albedo), goes through the same Base Color correction as
    :func:`derive_images`, and replaces the image of the material's ``base_color`` node.
    """
    from glossscan_core import errors, imageio, microfacet
    maps_dir = Path(obj.get(PROP_MAPS, ""))
    material = obj.active_material
    node = material.node_tree.nodes.get("base_color") if material and material.node_tree else None
    if not maps_dir.is_dir() or node is None:
        raise SheetError(f"{obj.name} is not a GlossScan sheet with a base colour node: build the material again")
    path = maps_dir / DERIVED_DIR / TEXTURES["base_color"][0]
    light = (1.0, 1.0, 1.0)
    if illuminant:
        from glossscan_core.colorimetry.relight import albedo_under_illuminant
        try:
            albedo, light_rgb = albedo_under_illuminant(maps_dir, illuminant, adaptation or None)
            level = imageio.read_exr(maps_dir / DERIVED_DIR / TEXTURES["specular"][0])[0][..., 0]
        except errors.GlossScanError as exc:
            raise SheetError(str(exc)) from exc
        light = tuple(float(v) for v in light_rgb)
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in Path(illuminant).stem)
        path = path.with_name(f"base_color_{safe}{'_' + adaptation if adaptation else ''}.exr")
        imageio.write_exr(path, microfacet.base_color_from_albedo(albedo, level),
                          attributes={"glossscan:illuminant": str(illuminant),
                                      "glossscan:adaptation": str(adaptation or "none")})
    elif not path.is_file():
        derive_images(maps_dir)
    packed = node.image is not None and node.image.packed_file is not None
    node.image = _load_image(node.image.name if node.image else f"{obj.name} base_color", path,
                             TEXTURES["base_color"][1], packed)
    obj["glossscan_illuminant"] = illuminant
    return light
