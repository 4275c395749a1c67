"""Shared test set-up: the repository's script folders importable, and the helpers of tests/support.py.

Tests are grouped as the packages they test (tests/normals/ for glossscan_core.normals, …);
tests of top-level core modules stay in tests/.
"""
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent
# support.py for every test module; render_scripts/ (cycles_scanner, validate, _addon) as plain
# modules, as the scripts themselves import them. (benchmarks/ stays off the path: its colour.py
# would shadow colour-science.)
for folder in (TESTS, TESTS.parent / "render_scripts"):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
