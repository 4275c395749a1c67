"""glossscan_core.exr_tiles: tiled, mip-mapped OpenEXR written in bands, read back by real readers.

Every file is read by OpenEXR's Python bindings (level 0: they read no other), by
glossscan_core.imageio.read_exr, by OpenImageIO on OpenEXR's C++ library (every level, in a
subprocess: the module bundled with bpy), by Debian's exrheader and exrinfo (OpenEXR's own tools:
``make system-deps`` installs them), and one by Blender."""
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from glossscan_core.exr_tiles import TiledExrWriter, mip_level_sizes
from glossscan_core.imageio import probe_image, read_exr

H, W = 300, 517          # not a multiple of any tile size below
CASES = [(c, half, comp, mip) for c in (1, 3) for half in (False, True) for comp in ("none", "zip")
         for mip in (True, False)]
NAMES = {1: ("Y",), 3: ("R", "G", "B")}


def image(h, w, c, seed=0, smooth=False):
    """Values of a test image: random (stored raw even with ZIP: not compressible) or smooth and
    quantised to 1/256 (ZIP shrinks it several times)."""
    rng = np.random.default_rng(seed)
    if smooth:
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        planes = [np.sin(x / 40 + k) * np.cos(y / 30) + 0.1 * k for k in range(c)]
        return (np.round(np.stack(planes, -1) * 256) / 256).astype(np.float32)
    return (rng.random((h, w, c)) * 2 - 0.5).astype(np.float32)


def write(path, values, names, seed=0, **options):
    """Write ``values`` through TiledExrWriter in bands of random heights (1 … 90 rows)."""
    rng = np.random.default_rng(seed)
    h = values.shape[0]
    with TiledExrWriter(path, h, values.shape[1], names, **options) as out:
        row = 0
        while row < h:
            n = int(rng.integers(1, 91))
            band = values[row:row + n]
            out.write_rows(band[..., 0] if band.shape[2] == 1 and n % 2 else band)   # (h, W) too
            row += n
    return path


def reference_levels(values, mipmap=True):
    """Every level by an independent whole-image 2 × 2 box filter (float64), ROUND_DOWN."""
    levels = [values.astype(np.float64)]
    for h, w in mip_level_sizes(*values.shape[:2], mipmap)[1:]:
        a = levels[-1]
        if a.shape[0] > 1:
            a = (a[0:2 * h:2] + a[1:2 * h:2]) / 2
        if a.shape[1] > 1:
            a = (a[:, 0:2 * w:2] + a[:, 1:2 * w:2]) / 2
        levels.append(a)
    return levels


def bpy_site_packages():
    """The site-packages of the Python that bpy bundles (it holds OpenImageIO)."""
    spec = importlib.util.find_spec("bpy")
    assert spec is not None, "bpy is not installed: run `make setup`"
    found = sorted(Path(spec.submodule_search_locations[0]).glob("*/python/lib/python3*/site-packages/OpenImageIO"))
    assert found, "bpy's bundled OpenImageIO module is missing"
    return found[0].parent


OIIO_READER = """
import json, sys
import numpy as np
sys.path.append(sys.argv[1])
import OpenImageIO as oiio
out = {}
for path in sys.argv[3:]:
    inp = oiio.ImageInput.open(path)
    assert inp is not None, oiio.geterror()
    levels, level = [], 0
    while inp.seek_subimage(0, level):
        spec = inp.spec()
        pixels = inp.read_image(format="float")
        assert pixels is not None, inp.geterror()
        name = f"{path}.level{level}.npy"
        np.save(name, pixels.reshape(spec.height, spec.width, spec.nchannels))
        levels.append({"file": name, "channels": list(spec.channelnames), "tile": [spec.tile_width, spec.tile_height]})
        level += 1
    inp.close()
    out[path] = levels
open(sys.argv[2], "w").write(json.dumps(out))
"""


def oiio_levels(paths, folder):
    """{path: [(channels, tile size, pixels) per level]} as OpenImageIO reads the files."""
    report = folder / "oiio.json"
    subprocess.run([sys.executable, "-c", OIIO_READER, str(bpy_site_packages()), str(report), *map(str, paths)],
                   check=True, timeout=120)
    return {Path(p): [(lv["channels"], lv["tile"], np.load(lv["file"])) for lv in levels]
            for p, levels in json.loads(report.read_text()).items()}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """Every case written once (tile 64: 5 × 9 tiles at level 0), and what OpenImageIO reads of it."""
    folder = tmp_path_factory.mktemp("tiles")
    files = {}
    for i, (c, half, comp, mip) in enumerate(CASES):
        values = image(H, W, c, seed=i)
        path = write(folder / f"case{i}.exr", values, NAMES[c], seed=i, half=half, compression=comp,
                     tile=64, mipmap=mip, attributes={"glossscan:meaning": f"case {i}", "glossscan:dpi": "600"})
        files[(c, half, comp, mip)] = (path, values)
    return files, oiio_levels([p for p, _ in files.values()], folder)


def assert_level(got, expected, half, level=0):
    """``got`` holds ``expected`` as stored: float32, or rounded to half floats (the reduced
    levels, filtered in float32 before rounding, within one half-float step of the reference)."""
    if half:
        stored = expected.astype(np.float32).astype(np.float16)
        if level == 0:
            np.testing.assert_array_equal(got, stored.astype(np.float32))
        else:
            assert (np.abs(got - expected) <= np.spacing(np.abs(stored)).astype(np.float64)).all()
    else:
        np.testing.assert_allclose(got, expected, rtol=0, atol=4e-7)


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}ch-{'half' if c[1] else 'float'}-{c[2]}-"
                                                      f"{'mip' if c[3] else 'one'}")
def test_every_reader_gets_the_values(written, case):
    files, oiio = written
    path, values = files[case]
    c, half, comp, mip = case
    names = NAMES[c]
    # OpenEXR's bindings: level 0 and the header
    part = OpenEXR.File(str(path), separate_channels=True).parts[0]
    tiles = part.header["tiles"]
    assert (tiles.xSize, tiles.ySize, tiles.roundingMode) == (64, 64, OpenEXR.ROUND_DOWN)
    assert tiles.mode == (OpenEXR.MIPMAP_LEVELS if mip else OpenEXR.ONE_LEVEL)
    assert part.header["compression"] == (OpenEXR.ZIP_COMPRESSION if comp == "zip" else OpenEXR.NO_COMPRESSION)
    assert part.header["glossscan:dpi"] == "600" and part.header["glossscan:meaning"].startswith("case ")
    for i, n in enumerate(names):
        assert part.channels[n].pixels.dtype == (np.float16 if half else np.float32)
        assert_level(part.channels[n].pixels.astype(np.float32), values[..., i], half)
    # the project's reader, in the order written
    array, got_names = read_exr(path)
    assert got_names == list(names) and array.shape == (H, W, c)
    assert_level(array, values, half)
    assert probe_image(path) == (H, W, c)
    # OpenImageIO on OpenEXR's C++ library: every level against the box-filtered reference
    expected = reference_levels(values, mip)
    levels = oiio[path]
    assert len(levels) == len(expected) == (10 if mip else 1)       # floor(log2(517)) + 1
    for level, ((channels, tile, pixels), ref) in enumerate(zip(levels, expected)):
        assert pixels.shape == ref.shape, f"level {level}"
        assert tile == [64, 64]
        order = [channels.index(n) for n in names]
        assert_level(pixels[..., order], ref, half, level)


def test_level_sizes_round_down():
    assert mip_level_sizes(300, 517) == [(300, 517), (150, 258), (75, 129), (37, 64), (18, 32), (9, 16), (4, 8),
                                         (2, 4), (1, 2), (1, 1)]
    assert mip_level_sizes(1, 1) == [(1, 1)]
    assert mip_level_sizes(5, 1) == [(5, 1), (2, 1), (1, 1)]
    assert mip_level_sizes(300, 517, mipmap=False) == [(300, 517)]


def test_zip_tiles_are_deflated_and_incompressible_ones_stored_raw(tmp_path):
    smooth = image(H, W, 3, smooth=True)
    noisy = image(H, W, 3, seed=4)
    sizes = {}
    for name, values in (("smooth", smooth), ("noisy", noisy)):
        for comp in ("none", "zip"):
            path = write(tmp_path / f"{name}-{comp}.exr", values, NAMES[3], compression=comp, tile=128)
            sizes[name, comp] = path.stat().st_size
            assert_level(read_exr(path)[0], values, False)
    assert sizes["smooth", "zip"] < 0.5 * sizes["smooth", "none"]           # deflated tiles decode
    assert sizes["noisy", "none"] * 0.97 < sizes["noisy", "zip"] <= sizes["noisy", "none"]   # raw fallback
    levels = oiio_levels([tmp_path / "smooth-zip.exr"], tmp_path)[tmp_path / "smooth-zip.exr"]
    for (_, _, pixels), ref in zip(levels, reference_levels(smooth)):
        assert_level(pixels[..., [0, 1, 2]], ref, False)


def test_openexr_tools_read_the_header_and_levels(written):
    files, _ = written
    path, _ = files[(3, True, "zip", True)]
    for tool in ("exrheader", "exrinfo"):
        assert shutil.which(tool), f"{tool} is missing: run `make system-deps` (Debian package openexr)"
    header = subprocess.run(["exrheader", str(path)], capture_output=True, text=True, check=True, timeout=60).stdout
    assert "(incomplete)" not in header
    for line in ("flags 0x200", "mip-map", "tile size 64 by 64 pixels", "level sizes rounded down",
                 "dataWindow (type box2i): (0 0) - (516 299)", 'glossscan:meaning (type string): "case',
                 "16-bit floating-point", "compression (type compression): zip"):
        assert line in header, line
    info = subprocess.run(["exrinfo", "-v", str(path)], capture_output=True, text=True, check=True, timeout=60).stdout
    assert "tiled image has levels: x 10 y 10" in info
    assert "x tile count: 9 (sz 517) 5 (sz 258) 3 (sz 129) 1 (sz 64)" in info


BLENDER_READER = """
import sys
import numpy as np
import bpy
image = bpy.data.images.load(sys.argv[1])
w, h = image.size
pixels = np.empty(w * h * image.channels, np.float32)
image.pixels.foreach_get(pixels)
np.save(sys.argv[2], pixels.reshape(h, w, image.channels)[::-1])    # Blender rows are bottom-up
"""


def test_blender_loads_a_tiled_mipmapped_file(written, tmp_path):
    path, values = written[0][(3, False, "zip", True)]
    out = tmp_path / "blender.npy"
    subprocess.run([sys.executable, "-c", BLENDER_READER, str(path), str(out)], check=True, timeout=300,
                   capture_output=True)
    pixels = np.load(out)
    assert pixels.shape == (H, W, 4)
    np.testing.assert_array_equal(pixels[..., :3], values)


# --------------------------------------------------------------------------- never a partial file
def test_an_exception_leaves_no_file_and_keeps_the_old_one(tmp_path):
    target = tmp_path / "map.exr"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="stage failed"), TiledExrWriter(target, 100, 40, ("Y",), tile=16) as out:
        out.write_rows(np.zeros((50, 40), np.float32))
        raise RuntimeError("stage failed")
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["map.exr"]


def test_too_few_rows_publish_nothing(tmp_path):
    out = TiledExrWriter(tmp_path / "map.exr", 100, 40, ("R", "G", "B"), tile=16)
    out.write_rows(np.zeros((99, 40, 3), np.float32))
    with pytest.raises(ValueError, match="closed after 99 of 100 rows"):
        out.close()
    assert list(tmp_path.iterdir()) == []
    out.close()                                              # closing again is a no-op
    with pytest.raises(ValueError, match="already closed"):
        out.write_rows(np.zeros((1, 40, 3), np.float32))


def test_abort_removes_the_temporary_file(tmp_path):
    out = TiledExrWriter(tmp_path / "map.exr", 10, 10, ("Y",))
    assert len(list(tmp_path.iterdir())) == 1                # the hidden temporary file
    out.write_rows(np.ones((4, 10), np.float32))
    out.abort()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("band,message", [
    (np.zeros((5, 41, 3)), r"a band must be \(rows, 40, 3\)"),
    (np.zeros((5, 40, 1)), r"a band must be \(rows, 40, 3\)"),
    (np.zeros((0, 40, 3)), "rows ≥ 1"),
    (np.zeros((21, 40, 3)), "21 more rows after 0 exceed the image height 20"),
])
def test_bad_bands_are_refused_and_the_file_stays_writable(tmp_path, band, message):
    with TiledExrWriter(tmp_path / "m.exr", 20, 40, ("R", "G", "B"), tile=8) as out:
        with pytest.raises(ValueError, match=message):
            out.write_rows(band)
        out.write_rows(np.full((20, 40, 3), 0.5, np.float32))
    assert (read_exr(tmp_path / "m.exr")[0] == 0.5).all()


@pytest.mark.parametrize("kwargs,error,message", [
    ({"channels": ("R", "R")}, ValueError, "distinct"),
    ({"channels": ("a,b",)}, ValueError, "without commas"),
    ({"channels": ()}, ValueError, "distinct"),
    ({"compression": "piz"}, ValueError, "compression 'piz'"),
    ({"tile": 0}, ValueError, "tile 0"),
    ({"height": 0}, ValueError, "height 0"),
    ({"attributes": {"tiles": "x"}}, ValueError, "standard EXR attribute"),
    ({"attributes": {"glossscan.channels": "x"}}, ValueError, "standard EXR attribute"),
    ({"attributes": {"k": 1}}, TypeError, "string pair"),
    ({"attributes": {"x" * 256: "v"}}, ValueError, "longer than 255 bytes"),
])
def test_bad_arguments_are_refused_before_any_file(tmp_path, kwargs, error, message):
    args = {"path": tmp_path / "m.exr", "height": 8, "width": 8, "channels": ("Y",), **kwargs}
    with pytest.raises(error, match=message):
        TiledExrWriter(**args)
    assert list(tmp_path.iterdir()) == []


def test_long_attribute_names_set_the_long_names_flag(tmp_path):
    name = "glossscan:" + "a" * 40
    path = write(tmp_path / "long.exr", image(20, 30, 1), ("Y",), tile=16, attributes={name: "value"})
    assert int.from_bytes(path.read_bytes()[4:8], "little") == 0x200 | 0x400 | 2
    assert OpenEXR.File(str(path)).parts[0].header[name] == "value"


# --------------------------------------------------------------------------- bounded memory
# peak resident memory of the probe's own address space: VmHWM (ru_maxrss would start from the
# pytest process's peak, which a child inherits on Linux)
MEMORY_PROBE = """
import sys
import numpy as np
from glossscan_core.exr_tiles import TiledExrWriter
height, width = int(sys.argv[2]), 2048
band = np.random.default_rng(0).random((128, width, 3)).astype(np.float32)
with TiledExrWriter(sys.argv[1] + "/warm.exr", 256, width, ("R", "G", "B")) as out:   # imports, pools
    out.write_rows(band); out.write_rows(band)
def peak_kib():
    return int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0])
before = peak_kib()
with TiledExrWriter(sys.argv[1] + "/tall.exr", height, width, ("R", "G", "B"), compression="zip") as out:
    for row in range(0, height, 128):
        out.write_rows(band)
print(peak_kib() - before)
"""


def test_memory_does_not_grow_with_the_height(tmp_path):
    """Peak RSS growth (KiB) writing a 2048-px-wide RGB file 1024 and 8192 rows high (24 / 192 MiB
    of float32): one tile row per level is 2 × 6 MiB, whatever the height."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    growth = {}
    for height in (1024, 8192):
        run = subprocess.run([sys.executable, "-c", MEMORY_PROBE, str(tmp_path), str(height)],
                             capture_output=True, text=True, check=True, timeout=120, env=env)
        growth[height] = int(run.stdout.split()[-1])
        assert probe_image(tmp_path / "tall.exr") == (height, 2048, 3)
    assert growth[8192] < growth[1024] + 8 * 1024, growth                # not 168 MiB more
    assert growth[8192] < 40 * 1024, growth
