"""GlossScan core: turn flat-bed scanner passes into appearance maps (numpy/scipy only, no bpy)."""

__version__ = "0.1.0"
