"""Publishing a map set: every file written into a temporary folder, synced, then moved into place.

The maps themselves are written by :meth:`glossscan_core.maps.MapSet.write`; this adds the
previews and report.json.
"""
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import OutputExistsError
from ..imageio import atomic_write_text, sync_tree, write_png16
from ..maps import PREVIEW_DIR, REPORT_FILE, MapSet
from ..relight import to_display

#: longest edge of the PNG previews, pixels.
PREVIEW_EDGE = 1024


def check_output(session_root, out_dir, force):
    session_root = Path(session_root).resolve()
    if out_dir == session_root or out_dir in session_root.parents:
        raise OutputExistsError(f"the output folder {out_dir} holds the session itself; choose another --out")
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputExistsError(f"{out_dir} exists and is not a folder; choose another --out")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not force:
        raise OutputExistsError(f"the output folder {out_dir} exists and is not empty; "
                                "choose another --out or pass --force to replace it")


def _preview(image, edge=PREVIEW_EDGE):
    step = max(1, int(np.ceil(max(image.shape[:2]) / edge)))
    return image[::step, ::step]


def _normalised(x):
    lo, hi = np.nanpercentile(x, [0.5, 99.5])
    return np.clip((x - lo) / max(hi - lo, 1e-12), 0, 1)


def write_map_set(out_dir, session, maps, height, gloss, labels, report, timings, t_start):
    """Write every file into a fresh temporary folder, then move it to ``out_dir`` in one step.

    maps: the normals stage's NormalMaps; gloss: the gloss stage's GlossMaps or None.
    """
    sigma_map, k_map, gloss_conf = (gloss.sigma, gloss.k, gloss.confidence) if gloss else (None, None, None)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        clock = time.perf_counter()
        map_set = MapSet(albedo=maps.albedo, normal=maps.normal, height=height, sigma=sigma_map, k=k_map,
                         normal_confidence=maps.confidence, gloss_confidence=gloss_conf, labels=labels,
                         dpi=session.dpi)
        # file names, meanings, compression and half floats: maps.MAP_FILES; synced all at once below
        map_set.write(tmp, {"glossscan:session": str(session.root)}, durable=False)
        timings["write_exr"] = time.perf_counter() - clock
        clock = time.perf_counter()
        preview = tmp / PREVIEW_DIR
        preview.mkdir()
        write_png16(preview / "albedo.png", to_display(_preview(maps.albedo)))
        write_png16(preview / "normal.png", 0.5 * _preview(maps.normal) + 0.5)
        write_png16(preview / "height.png", _normalised(_preview(height)))
        if sigma_map is not None:
            write_png16(preview / "roughness.png", np.clip(_preview(sigma_map), 0, 1))
            write_png16(preview / "specular.png", _normalised(_preview(k_map)))
        timings["write_previews"] = time.perf_counter() - clock
        clock = time.perf_counter()
        sync_tree(tmp)   # every map durable before the folder is published by the rename
        timings["sync"] = time.perf_counter() - clock
        timings["total"] = time.perf_counter() - t_start
        report["timings_s"] = {key: round(v, 3) for key, v in timings.items()}
        report["files"] = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()) + [REPORT_FILE]
        atomic_write_text(tmp / REPORT_FILE, json.dumps(report, indent=2) + "\n")
        os.chmod(tmp, 0o755)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report["files"]
