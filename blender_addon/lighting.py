"""Relight preview rig: a sun at a chosen elevation and azimuth, an environment, a top camera.

Directions follow docs/conventions.md with the sheet built by :func:`material.build_sheet` lying in
the world XY plane (+X right, +Y up the image, +Z toward the viewer), so a light direction s
of the sheet frame is the same vector in world space. A sun of strength π gives a Lambertian of
albedo ρ the value ρ·cos θ (docs/conventions.md, Blender facts): renders are then in the core's pixel units.
"""
import math

import bpy
from glossscan_core.geometry import direction_from_angles
from mathutils import Vector

SUN = "GlossScan Sun"
CAMERA = "GlossScan Camera"
WORLD = "GlossScan World"
#: sun strength that makes renders read in the pixel units of docs/conventions.md.
CALIBRATED_SUN = math.pi


def _object(scene, name, data):
    obj = bpy.data.objects.get(name)
    if obj is None:
        obj = bpy.data.objects.new(name, data)
    if obj.name not in scene.collection.all_objects:
        scene.collection.objects.link(obj)
    return obj


def set_sun(scene, elevation_deg, azimuth_deg, strength=CALIBRATED_SUN, angle_deg=0.0):
    """Create or move the rig's sun so that it shines from (elevation, azimuth); returns it."""
    data = bpy.data.lights.get(SUN) or bpy.data.lights.new(SUN, "SUN")
    data.energy = strength
    data.angle = math.radians(angle_deg)
    sun = _object(scene, SUN, data)
    sun.rotation_mode = "QUATERNION"
    # a sun light shines along its local −Z: turn local +Z toward the light
    toward = Vector(direction_from_angles(elevation_deg, azimuth_deg))
    sun.rotation_quaternion = Vector((0.0, 0.0, 1.0)).rotation_difference(toward)
    sun.location = (0.0, 0.0, 1.0)
    return sun


def set_environment(scene, strength=0.0, color=(1.0, 1.0, 1.0)):
    """A uniform environment of ``strength`` (0: black, for calibrated renders)."""
    world = bpy.data.worlds.get(WORLD) or bpy.data.worlds.new(WORLD)
    background = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    background.inputs["Strength"].default_value = strength
    background.inputs["Color"].default_value = (*color, 1.0)
    scene.world = world
    return world


def set_camera(scene, obj, pixels_long_edge=None):
    """Orthographic camera looking down −Z over ``obj``; resolution = the sheet's aspect."""
    data = bpy.data.cameras.get(CAMERA) or bpy.data.cameras.new(CAMERA)
    data.type = "ORTHO"
    width, height = obj.dimensions.x, obj.dimensions.y
    data.ortho_scale = max(width, height)
    cam = _object(scene, CAMERA, data)
    cam.location = (obj.location.x, obj.location.y, obj.location.z + max(width, height) + 0.1)
    cam.rotation_euler = (0.0, 0.0, 0.0)
    scene.camera = cam
    if pixels_long_edge:
        long_edge = max(width, height)
        scene.render.resolution_x = max(1, round(pixels_long_edge * width / long_edge))
        scene.render.resolution_y = max(1, round(pixels_long_edge * height / long_edge))
        scene.render.resolution_percentage = 100
    return cam


def setup_relight(scene, obj, elevation_deg=45.0, azimuth_deg=-90.0, sun_strength=CALIBRATED_SUN,
                  environment=0.0, samples=16, pixels_long_edge=None):
    """The whole rig for ``obj`` and Cycles on the CPU, linear 'Standard' view; returns the sun."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.view_settings.view_transform = "Standard"
    set_environment(scene, environment)
    set_camera(scene, obj, pixels_long_edge)
    return set_sun(scene, elevation_deg, azimuth_deg, sun_strength)
