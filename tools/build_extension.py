"""Build the GlossScan Blender extension zips with bundled wheels, then validate them.

    python tools/build_extension.py [--platform linux-x64 ...] [--out dist] [--wheels build/wheels]

1. builds the glossscan_core wheel from this repository (``pip wheel --no-deps .``);
2. per Blender platform, ``pip download --only-binary=:all: --platform TAG... --python-version
   3.11`` the unmodified wheels of what the core needs inside Blender (its dependencies from
   pyproject.toml, pinned by requirements.txt as constraints) plus pyusb and libusb-package,
   cached under ``--wheels`` — never numpy, which Blender ships;
3. stages ``blender_addon/*.py``, the Cycles scanner ``render_scripts/cycles_scanner.py`` (the
   Scan panel's simulated scanner; never registered), the top-level ``blender_manifest.toml``
   (with the ``wheels`` list and the chosen ``platforms`` written in) and ``wheels/`` into
   ``build/staging/<platforms>/``;
4. runs Blender's own extension tool from the bpy wheel: ``blender_ext.py build
   --split-platforms`` and ``blender_ext.py validate`` on every zip.

Prints one line per zip: its path, size and platform.
"""
import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYTHON_VERSION = "3.11"
#: wheel platform tags pip may pick per Blender platform (Blender 4.2–5.0: glibc ≥ 2.28,
#: macOS ≥ 11.2, 64-bit Windows). scipy publishes arm64 macOS wheels only for macOS ≥ 12
#: (macosx_12_0_arm64), so the macos-arm64 zip needs macOS 12 or later.
PLATFORM_TAGS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_26_x86_64",
                  "manylinux_2_24_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64",
                  "manylinux2010_x86_64", "manylinux1_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_12_0_arm64", "macosx_11_0_arm64", "macosx_10_9_universal2", "macosx_10_13_universal2"]
                   + [f"macosx_{v}_universal2" for v in ("10_15", "11_0")],
    "macos-x64": [f"macosx_10_{m}_x86_64" for m in range(9, 16)] + ["macosx_11_0_x86_64"]
                 + [f"macosx_{v}_universal2" for v in ("10_9", "10_13", "10_15", "11_0")],
}
#: beyond glossscan_core's own dependencies: the lamp controller's USB stack.
EXTRA_REQUIREMENTS = ["pyusb", "libusb-package"]
#: never bundled: Blender ships its own numpy.
EXCLUDED = ("numpy",)
#: modules outside blender_addon/ that the extension carries beside the add-on's own.
EXTRA_MODULES = (ROOT / "render_scripts" / "cycles_scanner.py",)


class BuildError(Exception):
    pass


def blender_ext():
    """Path of Blender's extension tool inside the installed bpy wheel."""
    import importlib.util
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the bpy module is not installed: run 'make setup'")
    base = Path(next(iter(spec.submodule_search_locations)))
    found = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise BuildError(f"blender_ext.py not found under {base}")
    return found[-1]


def run(cmd, **kw):
    print("+", " ".join(map(str, cmd)), file=sys.stderr, flush=True)
    proc = subprocess.run(list(map(str, cmd)), text=True, capture_output=True, **kw)
    if proc.returncode != 0:
        raise BuildError(f"{cmd[0]} {cmd[1] if len(cmd) > 1 else ''} failed ({proc.returncode}):\n"
                         f"{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc.stdout


def core_wheel(cache):
    """Build the glossscan_core wheel of this checkout into ``cache/core`` (rebuilt every time)."""
    out = cache / "core"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir", out, ROOT])
    wheels = sorted(out.glob("glossscan_core-*.whl"))
    if len(wheels) != 1:
        raise BuildError(f"expected one glossscan_core wheel in {out}, found {wheels}")
    return wheels[0]


def download(platform, core, cache):
    """Unmodified wheels for ``platform`` (cached); returns their paths, numpy left out."""
    dest = cache / platform
    dest.mkdir(parents=True, exist_ok=True)
    for stale in dest.glob("glossscan_core-*.whl"):  # pip would take its old metadata (dependencies)
        stale.unlink()
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:",
           "--python-version", PYTHON_VERSION, "--implementation", "cp", "--dest", dest,
           "--constraint", ROOT / "requirements.txt"]
    for tag in PLATFORM_TAGS[platform]:
        cmd += ["--platform", tag]
    run(cmd + [core, *EXTRA_REQUIREMENTS])
    keep = []
    for wheel in sorted(dest.glob("*.whl")):
        dist = wheel.name.split("-")[0].lower().replace("_", "-")
        if dist in EXCLUDED or dist == "glossscan-core":
            continue
        keep.append(wheel)
    return [core, *keep]


def stage(platforms, wheels, staging):
    """Assemble the extension's source folder: add-on code, manifest with wheels, wheels/."""
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "wheels").mkdir(parents=True)
    for src in [*sorted((ROOT / "blender_addon").glob("*.py")), *EXTRA_MODULES]:
        shutil.copy2(src, staging / src.name)
    names = []
    for wheel in wheels:
        if wheel.name not in names:
            shutil.copy2(wheel, staging / "wheels" / wheel.name)
            names.append(wheel.name)
    manifest = (ROOT / "blender_manifest.toml").read_text(encoding="utf-8")
    manifest, n = re.subn(r"(?m)^platforms\s*=.*$", "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]",
                          manifest)
    if n != 1:
        raise BuildError("blender_manifest.toml must have one top-level 'platforms = [...]' line")
    wheel_lines = "wheels = [\n" + "".join(f'  "./wheels/{name}",\n' for name in sorted(names)) + "]\n"
    manifest = manifest.replace("\n[permissions]", "\n" + wheel_lines + "\n[permissions]", 1)
    (staging / "blender_manifest.toml").write_text(manifest, encoding="utf-8")
    return names


def build(platforms, out_dir, cache):
    cache, out_dir = Path(cache).resolve(), Path(out_dir).resolve()
    core = core_wheel(cache)
    wheels = []
    for platform in platforms:
        wheels += download(platform, core, cache)
    staging = ROOT / "build" / "staging" / "-".join(platforms)
    stage(platforms, wheels, staging)
    out_dir.mkdir(parents=True, exist_ok=True)
    for old in out_dir.glob("glossscan-*.zip"):
        old.unlink()
    tool = blender_ext()
    run([sys.executable, tool, "build", "--source-dir", staging, "--output-dir", out_dir, "--split-platforms"])
    zips = sorted(out_dir.glob("glossscan-*.zip"))
    if len(zips) != len(platforms):
        raise BuildError(f"expected {len(platforms)} zips in {out_dir}, found {[z.name for z in zips]}")
    for z in zips:
        run([sys.executable, tool, "validate", z])
        print(f"{z}  {z.stat().st_size / 1e6:.1f} MB  validated")
    return zips


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--platform", action="append", choices=sorted(PLATFORM_TAGS),
                        help="Blender platform (repeat; default: all four)")
    parser.add_argument("--out", default=ROOT / "dist", type=Path, help="folder for the zips")
    parser.add_argument("--wheels", default=ROOT / "build" / "wheels", type=Path, help="wheel cache")
    args = parser.parse_args(argv)
    try:
        build(args.platform or list(PLATFORM_TAGS), args.out, args.wheels)
    except BuildError as exc:
        print(f"build_extension: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
