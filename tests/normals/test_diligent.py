"""Photometric stereo on real photographs with ground truth: DiLiGenT ball and bear.

The data is not part of the repository: set GLOSSSCAN_DILIGENT to the folder that holds
``ballPNG/`` and ``bearPNG/``. Without it these tests are left out (pytest says so); with
GLOSSSCAN_REQUIRE_DATA=1, as CI sets, a missing data set fails them instead.
"""
import os
import sys

import pytest

from support import ROOT

sys.path.append(str(ROOT / "benchmarks"))   # appended: its colour.py must not shadow colour-science
from diligent import DATA_VARIABLE, as_images, data_root, load  # noqa: E402

from glossscan_core.geometry import angular_error_deg  # noqa: E402
from glossscan_core.normals.photometric_stereo import least_squares, robust  # noqa: E402


REQUIRED = os.environ.get("GLOSSSCAN_REQUIRE_DATA") == "1"
pytestmark = pytest.mark.skipif(data_root() is None and not REQUIRED,
                                reason=f"DiLiGenT data not given: set {DATA_VARIABLE}=DIR to run these tests")


@pytest.fixture(scope="module", params=["ball", "bear"])
def diligent(request):
    root = data_root()
    if root is None:
        pytest.fail(f"GLOSSSCAN_REQUIRE_DATA=1 but {DATA_VARIABLE} is not set: say where the DiLiGenT data is")
    folder = root / f"{request.param}PNG"
    if not folder.is_dir():
        pytest.fail(f"{DATA_VARIABLE}={root} has no {folder.name}/ folder: point it at the DiLiGenT objects")
    return request.param, load(folder)


def test_least_squares_matches_the_reference_figures(diligent):
    name, (raw, lights, intensities, truth) = diligent
    images, _ = as_images(raw, intensities, bits=8)
    err = angular_error_deg(least_squares(images, lights).normal[:, 0], truth).mean()
    assert abs(err - {"ball": 4.61, "bear": 9.14}[name]) < 0.2


def test_robust_meets_its_targets(diligent):
    name, (raw, lights, intensities, truth) = diligent
    images, valid = as_images(raw, intensities, bits=16)
    result = robust(images, lights, valid)
    err = angular_error_deg(result.normal[:, 0], truth).mean()
    assert err <= {"ball": 2.5, "bear": 7.3}[name]          # measured 2.01°, 6.03°
    assert not result.unsolved.any()
