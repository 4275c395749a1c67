"""Fit the σ, k → Principled BSDF mapping of glossscan_core.microfacet against Cycles renders.

Run as ``python render_scripts/fit_principled_mapping.py [--size 64] [--json out.json]`` (bpy
module) or ``blender -b -P render_scripts/fit_principled_mapping.py -- [ARGS]``.

Each measurement renders, with Cycles on the CPU, a black (base colour 0) Principled BSDF plane
seen orthographically from +z under one sun of strength π (docs/conventions.md, Blender facts: then a Lambertian of
albedo ρ reads ρ·cos θ, the pixel units of §3) placed like the scanner's reflector (0−δ°). A
float normal map of a 2-D grid of tilts (one texel per pixel, closest interpolation, 1-px box
filter) gives every pixel a known normal, hence a known lobe angle α and cos θ. The simplified
Torrance–Sparrow lobe ``k·exp(−α²/(2σ²))/cos θ`` (paper §3.3, eq. 1) is fitted to the pixels by
least squares; over a grid of roughness r and Specular IOR Level the script then fits

    a = r² = C_A · σ^P_A         and            F0 = 0.08 · level = C_F · σ^P_F · k,

and, on a flat albedo plane, the factor T(F0) = 1 − C_T·F0 by which the Principled dielectric
layer dims the diffuse base. It prints the constants to paste into glossscan_core/microfacet.py.
"""
import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

if __name__ == "__main__" and str(Path(__file__).resolve().parents[1]) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bpy  # noqa: E402

from glossscan_core.geometry import direction_from_angles, unit  # noqa: E402
from glossscan_core.imageio import read_exr  # noqa: E402
from glossscan_core.reflectance import SIGMA_MIN, lobe, lobe_angles  # noqa: E402
from glossscan_core.scanner import REFLECTOR_DELTA_DEG  # noqa: E402

#: light of the fit: the reflector pass of GEOMETRIES (elevation 85°, azimuth −90°).
LIGHT = direction_from_angles(90.0 - REFLECTOR_DELTA_DEG, -90.0)
#: largest tilt tan of the normal grid (±0.7 ≈ ±35°): covers the lobe for σ ≤ 0.3 rad.
MAX_TILT = 0.7


def tilt_normals(size, max_tilt=MAX_TILT):
    """(size, size, 3) unit normals ∝ (tx, ty, 1) on a grid, row 0 = top (+y)."""
    t = np.linspace(-max_tilt, max_tilt, size)
    tx, ty = np.meshgrid(t, t[::-1])
    return unit(np.stack([tx, ty, np.ones_like(tx)], -1)).astype(np.float32)


def _float_image(name, array):
    """A packed float Non-Color image from (H, W, 3) top-down data (Blender rows are bottom-up)."""
    h, w = array.shape[:2]
    image = bpy.data.images.new(name, w, h, alpha=False, float_buffer=True)
    image.colorspace_settings.name = "Non-Color"       # before the pixels (docs/conventions.md, Blender facts)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = array[::-1]
    image.pixels.foreach_set(rgba.ravel())
    image.pack()
    return image


def setup_scene(size, samples=4):
    """A fresh scene: orthographic camera looking down −z over a 1 m plane, black world, one sun."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.pixel_filter_type = "BOX"
    scene.cycles.filter_width = 1.0
    scene.cycles.seed = 0
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("black")
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = 1.0
    cam = bpy.data.objects.new("cam", cam_data)
    cam.location = (0, 0, 2)
    scene.collection.objects.link(cam)
    scene.camera = cam
    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.energy = float(np.pi)
    sun_data.angle = 0.0
    sun = bpy.data.objects.new("sun", sun_data)
    # a sun shines along its local −z: point local +z at the light direction
    sun.rotation_mode = "QUATERNION"
    sun.rotation_quaternion = _quat_z_to(LIGHT)
    scene.collection.objects.link(sun)
    mesh = bpy.data.meshes.new("plane")
    mesh.from_pydata([(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0), (-0.5, 0.5, 0)], [], [(0, 1, 2, 3)])
    uv = mesh.uv_layers.new(name="UVMap")
    for loop, co in zip(uv.data, [(0, 0), (1, 0), (1, 1), (0, 1)]):
        loop.uv = co
    plane = bpy.data.objects.new("plane", mesh)
    scene.collection.objects.link(plane)
    return scene, plane


def _quat_z_to(direction):
    """Quaternion (w, x, y, z) rotating +z onto ``direction``."""
    d = unit(np.asarray(direction, float))
    axis = np.cross([0.0, 0.0, 1.0], d)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    angle = np.arctan2(s, d[2])
    axis = axis / s * np.sin(angle / 2)
    return (float(np.cos(angle / 2)), *map(float, axis))


def set_material(plane, normal, base_color, roughness, level, distribution="GGX"):
    """Principled BSDF with a closest-interpolated normal map texture on the plane."""
    mat = bpy.data.materials.new("fit")
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.distribution = distribution
    bsdf.inputs["Base Color"].default_value = (*base_color, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Specular IOR Level"].default_value = level
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = _float_image("normal_grid", 0.5 * normal + 0.5)
    tex.interpolation = "Closest"
    nmap = nodes.new("ShaderNodeNormalMap")
    links.new(tex.outputs["Color"], nmap.inputs["Color"])
    links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])
    plane.data.materials.clear()
    plane.data.materials.append(mat)


def render(scene, path):
    """Render the scene to a float EXR and read it back: (H, W, 3) float32, row 0 = top."""
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return read_exr(path)[0][..., :3]


def fit_lobe(value, alpha, cos_theta):
    """Least-squares (σ, k) of k·exp(−α²/(2σ²))/cos θ to ``value`` (pixel units)."""
    from scipy.optimize import least_squares

    value, alpha, cos_theta = (np.ravel(x) for x in (value, alpha, cos_theta))
    y = value * cos_theta
    k0 = float(y.max())
    sel = y > 0.02 * k0
    s0 = float(np.sqrt(np.sum(y[sel] * alpha[sel] ** 2) / max(np.sum(y[sel]), 1e-12)))
    # wider than a scan's SIGMA_MAX, K_MAX: roughness 0.2, level 2 is k ≈ 22 (microfacet.torrance_sparrow_from_principled)
    res = least_squares(lambda p: lobe(alpha, cos_theta, *p) - value, [max(s0, SIGMA_MIN), k0],
                        bounds=([SIGMA_MIN, 0], [2.0, np.inf]))
    return float(res.x[0]), float(res.x[1])


def measure(roughnesses, levels, size=64, samples=4, workdir=None):
    """Fitted (σ, k) per (roughness, level) and the diffuse dimming per level: a dict."""
    workdir = Path(workdir or tempfile.mkdtemp(prefix="glossscan-fit-"))
    scene, plane = setup_scene(size, samples)
    normal = tilt_normals(size)
    alpha, cos_theta = lobe_angles(normal.astype(np.float64), LIGHT)
    rows = []
    for r in roughnesses:
        for lv in levels:
            set_material(plane, normal, (0.0, 0.0, 0.0), r, lv)
            value = render(scene, workdir / f"lobe_{r:.3f}_{lv:.3f}.exr").mean(axis=-1)
            sigma, k = fit_lobe(value.astype(np.float64), alpha, cos_theta)
            model = lobe(alpha, cos_theta, sigma, k)
            rel = float(np.sqrt(np.mean((model - value) ** 2)) / max(value.max(), 1e-12))
            rows.append({"roughness": r, "level": lv, "sigma": sigma, "k": k, "rms_rel": rel})
    flat = np.zeros_like(normal)
    flat[..., 2] = 1.0
    dimming = []
    for lv in levels:
        set_material(plane, flat, (0.5, 0.5, 0.5), 1.0, lv)       # roughness 1: lobe spread thin
        lit = render(scene, workdir / f"diffuse_{lv:.3f}.exr")
        set_material(plane, flat, (0.0, 0.0, 0.0), 1.0, lv)
        spec = render(scene, workdir / f"diffuse0_{lv:.3f}.exr")
        dimming.append({"level": lv, "T": float(np.median((lit - spec) / (0.5 * LIGHT[2])))})
    return {"lobes": rows, "diffuse": dimming}


def fit_constants(result):
    """C_A, P_A, C_F, P_F, C_T from :func:`measure`'s result.

    Power laws by linear least squares in log space: a = C_A·σ^P_A, F0/k = C_F·σ^P_F;
    diffuse dimming 1 − T = C_T·F0 through the origin.
    """
    rows = result["lobes"]
    log_sigma = np.log([r["sigma"] for r in rows])
    log_a = np.log([r["roughness"] ** 2 for r in rows])
    log_f0k = np.log([0.08 * r["level"] / r["k"] for r in rows])
    p_a, log_c_a = np.polyfit(log_sigma, log_a, 1)
    p_f, log_c_f = np.polyfit(log_sigma, log_f0k, 1)
    d = result["diffuse"]
    f0d = np.array([0.08 * x["level"] for x in d])
    one_minus_t = np.array([1.0 - x["T"] for x in d])
    c_t = float(np.sum(f0d * one_minus_t) / np.sum(f0d**2))
    return {"C_A": float(np.exp(log_c_a)), "P_A": float(p_a), "C_F": float(np.exp(log_c_f)),
            "P_F": float(p_f), "C_T": c_t}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=96)
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument("--roughness", type=float, nargs="+",
                        default=[0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6])
    parser.add_argument("--level", type=float, nargs="+", default=[0.1, 0.5, 2.0])
    parser.add_argument("--json", type=Path, help="write the measurements and constants here")
    args = parser.parse_args(argv)
    result = measure(args.roughness, args.level, args.size, args.samples)
    result["constants"] = fit_constants(result)
    for row in result["lobes"]:
        a = row["roughness"] ** 2
        print(f"roughness {row['roughness']:.3f} level {row['level']:.3f}: σ {row['sigma']:.4f} rad "
              f"k {row['k']:.4f}  a/σ {a / row['sigma']:.3f}  F0/(σ²k) {0.08 * row['level'] / (row['sigma']**2 * row['k']):.2f}"
              f"  rms/peak {row['rms_rel']:.4f}")
    for row in result["diffuse"]:
        print(f"level {row['level']:.3f}: diffuse factor T {row['T']:.4f}")
    c = result["constants"]
    print("constants for glossscan_core/microfacet.py:")
    for key in ("C_A", "P_A", "C_F", "P_F", "C_T"):
        print(f"{key} = {c[key]:.4f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
