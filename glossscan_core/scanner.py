"""The scanner and what it scans: lamp and reflector directions of each acquisition geometry,
rotate-and-rescan (paper §2, Figure 1), the goniometric series of the ground truth (§6), the
platen lid, and the one catalogue of synthetic sheets.

Azimuth −90° is the −y side (docs/conventions.md). The reflector sits at 0−δ° with δ = 5°, which
keeps the platen glass's own specular reflection out of the sensor.
"""
from dataclasses import dataclass

from .errors import SimulatorError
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
#: by 0, 90, 180 and 270° on the platen (counter-clockwise seen from the sensor), then the
#: reflector pass unturned.
ROTATE_AND_RESCAN = "rotate-and-rescan"
ROTATIONS = (0, 90, 180, 270)
#: every geometry a simulated scan can be made with: Figure 1's three and rotate-and-rescan.
ALL_GEOMETRIES = (*GEOMETRIES, ROTATE_AND_RESCAN)


def scanner_passes(geometry):
    """[(role, direction (3,) in the scanner frame, name, rotation°)] of ``geometry`` ∈ ALL_GEOMETRIES.

    Figure 1's geometries are :data:`GEOMETRIES` unturned; rotate-and-rescan is the 45° lamp
    (−y side) with the sheet turned by each of ROTATIONS, then the reflector unturned.
    """
    if geometry == ROTATE_AND_RESCAN:
        lamp = direction_from_angles(45.0, -90.0)
        out = [("diffuse", lamp, f"lamp 45°, sheet turned {r}°", r) for r in ROTATIONS]
        out.append(("specular", direction_from_angles(90.0 - REFLECTOR_DELTA_DEG, -90.0), "reflector 0−δ°", 0))
        return out
    if geometry not in GEOMETRIES:
        raise SimulatorError(f"unknown scanner geometry {geometry!r}; choose one of {', '.join(ALL_GEOMETRIES)}")
    return [(role, direction, name, 0) for role, direction, name in geometry_lights(geometry)]


# --------------------------------------------------------------------------- goniometric truth
#: The paper's goniometric ground truth (§6): a flat patch lit from −40° to 40° in 5° steps in the
#: y–z plane, seen from +z; the specular part is fitted with eq. (5).
GONIO_ANGLES_DEG = tuple(range(-40, 41, 5))


# --------------------------------------------------------------------------- the platen lid
#: Reflectance of the platen lid around a sheet. The two simulators give the lid's dark matte
#: backing different albedos, and each simulator's results are measured with its own.
#: The forward model's lid (``synthetic.on_platen``: flat, matte, the sheet's edge blurred by
#: 0.7 px), used by the §5 study's rotate-and-rescan cases and ``glossscan scan run --margin``.
FORWARD_MODEL_LID_ALBEDO = 0.05
#: The Cycles scanner's lid (``cycles_sheets.on_platen``: a matte material, σ 0.5 rad and k 0,
#: 0.1 mm below the sheet, whose cut edges show), used by the Cycles validation suite.
CYCLES_LID_ALBEDO = 0.08
#: The lid's white side, spectrally flat, under the colour-chart scans (``synthetic.simulate_chart``).
CHART_LID_REFLECTANCE = 0.85


# --------------------------------------------------------------------------- sheet catalogue
#: Generators of synthetic sheets. FORWARD_MODEL: ``synthetic.synthetic_sheet`` (true maps for the
#: core's Lambert + eq. 1 forward model; σ, k are arguments). CYCLES: ``cycles_sheets.make_sheet``
#: (height, albedo and labels into gloss materials of designed σ, k, rendered by
#: ``render_scripts/cycles_scanner.py``). A kind both build has the same name and idea, not the
#: same pixels: each generator's docstring says what it makes.
FORWARD_MODEL = "forward model"
CYCLES = "cycles"


@dataclass(frozen=True)
class SheetKind:
    """One kind of synthetic sheet: its name, what it is, and which generators build it.

    ``validation``: one of the cases of the Cycles validation suite (``render_scripts/validate.py``)
    and of the goniometric check (``render_scripts/gonio_check.py``).
    """

    name: str
    description: str
    generators: tuple
    validation: bool = False


#: The catalogue, in the order the CLIs list the kinds and the validation suite runs its cases.
SHEETS = (
    SheetKind("flat", "a plane, for checks", (FORWARD_MODEL, CYCLES)),
    SheetKind("bump", "one Gaussian bump", (FORWARD_MODEL, CYCLES)),
    SheetKind("bumps", "random Gaussian bumps, uniform colour and gloss (paper Figure 5)",
              (FORWARD_MODEL, CYCLES), validation=True),
    SheetKind("emboss", "raised glyph-like blocks on cream card", (CYCLES,), validation=True),
    SheetKind("crumple", "creased paper: soft folds of random direction", (CYCLES,), validation=True),
    SheetKind("print", "two materials, ink on paper, over gentle bumps", (FORWARD_MODEL, CYCLES), validation=True),
    SheetKind("gold", "a gold-sticker-like foil with a hammered relief", (CYCLES,), validation=True),
    SheetKind("fibre", "matte paper fibres", (CYCLES,), validation=True),
)


def sheet_kinds(*generators, validation=None):
    """Names of the catalogue's kinds, in catalogue order, that every one of ``generators`` builds
    (none given: any), and with ``validation`` as given (None: either)."""
    return tuple(s.name for s in SHEETS if all(g in s.generators for g in generators)
                 and (validation is None or s.validation == validation))


#: the kinds ``synthetic.synthetic_sheet`` builds (``glossscan synth``/``demo``/``scan --kind``).
FORWARD_MODEL_SHEETS = sheet_kinds(FORWARD_MODEL)
#: the kinds ``cycles_sheets.make_sheet`` builds (``render_scripts/render_session.py --sheet``).
CYCLES_SHEETS = sheet_kinds(CYCLES)
#: the cases of the Cycles validation suite.
VALIDATION_SHEETS = sheet_kinds(CYCLES, validation=True)
