"""The scanner's geometry: lamp and reflector directions of each acquisition geometry, and the
turns of rotate-and-rescan (paper §2, Figure 1).

Azimuth −90° is the −y side (docs/conventions.md). The reflector sits at 0−δ° with δ = 5°, which
keeps the platen glass's own specular reflection out of the sensor.
"""
from .geometry import direction_from_angles

#: Scanner geometries of the paper's Figure 1, as (role, elevation°, azimuth°, name).
#: Azimuth −90° is the −y side (docs/conventions.md). The reflector sits 0−δ° with δ = 5°.
REFLECTOR_DELTA_DEG = 5.0
GEOMETRIES = {
    "one-lamp": [("diffuse", 45.0, -90.0, "lamp 45°"),
                 ("specular", 90.0 - REFLECTOR_DELTA_DEG, -90.0, "reflector 0−δ°")],
    "two-lamp": [("diffuse", 45.0, -90.0, "lamp +45°"), ("diffuse", 45.0, 90.0, "lamp −45°"),
                 ("specular", 90.0 - REFLECTOR_DELTA_DEG, -90.0, "reflector 0−δ°")],
    "three-light": [("diffuse", 45.0, -90.0, "point light 1"), ("diffuse", 45.0, 30.0, "point light 2"),
                    ("diffuse", 45.0, 150.0, "point light 3"),
                    ("specular", 90.0 - REFLECTOR_DELTA_DEG, -90.0, "reflector 0−δ°")],
}


def geometry_lights(name):
    """[(role, direction (3,), name)] of a scanner geometry in GEOMETRIES."""
    if name not in GEOMETRIES:
        raise ValueError(f"unknown scanner geometry {name!r}; choose one of {', '.join(GEOMETRIES)}")
    return [(role, direction_from_angles(e, a), label) for role, e, a, label in GEOMETRIES[name]]


# --------------------------------------------------------------------------- rotate-and-rescan
#: Rotate-and-rescan on the one-lamp scanner of Figure 1 (a): the lamp pass with the sheet turned
#: by 0, 90, 180 and 270° on the platen, then the reflector pass unturned.
ROTATE_AND_RESCAN = "rotate-and-rescan"
ROTATIONS = (0, 90, 180, 270)
#: albedo of the platen lid around the sheet (matte, flat): the sheet's edges register the passes.
LID_ALBEDO = 0.05
