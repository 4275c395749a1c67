"""Side by side with a public robust photometric stereo: GlossScan's estimators and Matsushita's
RobustPhotometricStereo (its L2 and L1 solvers) on the same DiLiGenT pixels.

For each object (ball, bear; all 96 lights, 16-bit, each image divided by its light's intensity)
the grey samples of a seeded random subsample of the mask (``--peer-pixels``, the same pixels for
every method) go to the peer's ``RPS.solve`` — least squares (L2) and L1 residual minimisation by
IRLS — and to GlossScan's ``least_squares`` and ``robust``; GlossScan's two also run on the whole
mask. Each prints the mean angular error against the ground truth, the pixels, the seconds of the
solve alone and the pixels per second. GlossScan's ``robust`` is given the saturated samples as
invalid, as ``benchmarks/diligent.py`` does; the peer and ``least_squares`` see every sample.

    python benchmarks/peer.py [--root DILIGENT_DIR] [--peer PEER_DIR] [--peer-venv DIR]
                              [--peer-pixels N] [--objects ball,bear] [--peer-solvers L2,L1] [--json PATH]

``--root`` (default ``$GLOSSSCAN_DILIGENT``): the folder holding ``ballPNG/`` and ``bearPNG/``.
``--peer`` (default ``$GLOSSSCAN_PEER_RPS``): the peer's folder as it is published (``rps.py``,
``rpsnumerics.py`` and its own ``psutil.py``); its files are imported from there, unchanged.
The peer runs in a virtual environment of its own (``--peer-venv``, default ``out/peer-venv``),
made once with ``pip install scikit-learn opencv-python-headless numpy`` and reused, in a
subprocess that is handed the measurement matrix and the lights as ``.npy`` files
(``--peer-solvers L2,L1,SBL`` adds its sparse Bayesian learning, as slow as L1). GlossScan
uses every core this process may use (``GLOSSSCAN_THREADS``); the peer's solvers are its
single-process ones. ``--json PATH`` also writes every row as JSON (what ``tools/docs_figures.py``
renders into the docs). Other scripts call :func:`run`.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import venv
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.append(str(ROOT / "benchmarks"))     # appended: its colour.py must not shadow colour-science

from diligent import DATA_VARIABLE, as_images, data_root, load  # noqa: E402

from glossscan_core.geometry import angular_error_deg  # noqa: E402
from glossscan_core.normals.photometric_stereo import grey as grey_of, least_squares, robust  # noqa: E402
from glossscan_core.parallel import thread_count  # noqa: E402

#: environment variable naming the peer's folder (the one holding rps.py)
PEER_VARIABLE = "GLOSSSCAN_PEER_RPS"
PEER_VENV = ROOT / "out" / "peer-venv"
PEER_PACKAGES = ("scikit-learn", "opencv-python-headless", "numpy")
#: written into the peer's venv once its packages are installed
STAMP = ".glossscan-peer-installed"
OBJECTS = ("ball", "bear")
#: the peer's L1 solves 0.13–0.4 kpx/s: 5000 pixels keep both objects within about 3 minutes on 2 cores
PEER_PIXELS = 5000
SEED = 0
#: GlossScan's solves are timed this many times (after one warm-up call): the fastest counts
REPEATS = 3
#: the peer's solvers by the names the rows use (its RPS.… constants); L2 and L1 unless told otherwise
PEER_SOLVERS = {"L2": "L2_SOLVER", "L1": "L1_SOLVER", "SBL": "SBL_SOLVER"}
DEFAULT_SOLVERS = ("L2", "L1")

#: run in the peer's venv: python worker.py PEER_DIR FOLDER REPEATS SOLVER… → FOLDER/normal-SOLVER.npy, seconds on
#: stdout. Each solver is warmed up on a few pixels first; L2 (milliseconds) is timed as GlossScan's are.
WORKER = r'''
import json, sys, time
import numpy as np
peer, folder, repeats, solvers = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:]
sys.path.insert(0, peer)
import rps                                    # the peer's files as published (its psutil.py included)
M = np.load(folder + "/M.npy")                # (P, N) float64
L = np.load(folder + "/L.npy")                # (3, N) float64
seconds = {}
for name in solvers:
    method = getattr(rps.RPS, name)
    warm = rps.RPS()
    warm.M, warm.L = M[:16], L
    warm.solve(method)                        # a warm-up on 16 pixels: first calls into BLAS, sklearn
    best = float("inf")
    for _ in range(repeats if name == "L2_SOLVER" else 1):     # the fast one: fastest of a few, as GlossScan's
        solver = rps.RPS()
        solver.M, solver.L = M, L
        t = time.perf_counter()
        solver.solve(method)
        best = min(best, time.perf_counter() - t)
    seconds[name] = best
    np.save(folder + "/normal-" + name + ".npy", np.asarray(solver.N, dtype=np.float64))
import sklearn
print(json.dumps({"seconds": seconds, "numpy": np.__version__, "scikit-learn": sklearn.__version__}))
'''


class BenchmarkError(Exception):
    """Something the benchmark needs is missing: the message says what, on one line."""


def peer_root():
    """The peer's folder named by $GLOSSSCAN_PEER_RPS, or None when it is unset."""
    value = os.environ.get(PEER_VARIABLE, "").strip()
    return Path(value) if value else None


def peer_python(folder):
    """The interpreter of the peer's venv in ``folder``, made (once) with the peer's packages."""
    folder = Path(folder)
    python = folder / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    if (folder / STAMP).is_file() and python.is_file():
        return python
    if folder.exists() and any(folder.iterdir()) and not (folder / "pyvenv.cfg").is_file():
        raise BenchmarkError(f"{folder} is not empty and not a virtual environment: give --peer-venv a new folder")
    print(f"making the peer's environment in {folder}: pip install {' '.join(PEER_PACKAGES)} (once)", flush=True)
    try:
        venv.EnvBuilder(with_pip=True, clear=folder.exists()).create(folder)
    except Exception as exc:   # venv raises several kinds (OSError, CalledProcessError from ensurepip)
        raise BenchmarkError(f"cannot make the peer's virtual environment in {folder}: {exc}") from None
    done = subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *PEER_PACKAGES],
                          capture_output=True, text=True)
    if done.returncode != 0:
        why = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise BenchmarkError(f"cannot install {', '.join(PEER_PACKAGES)} into the peer's environment {folder} "
                             f"(pip exit status {done.returncode}): {why}")
    (folder / STAMP).write_text(" ".join(PEER_PACKAGES) + "\n")
    return python


def check_inputs(root, peer, objects):
    """Raise BenchmarkError unless the data and the peer's files are where they are said to be."""
    if root is None:
        raise BenchmarkError(f"say where the DiLiGenT data is: --root DIR or {DATA_VARIABLE}=DIR")
    missing = [f"{name}PNG" for name in objects if not (Path(root) / f"{name}PNG").is_dir()]
    if missing:
        raise BenchmarkError(f"{root} has no {', '.join(missing)} folder: point --root (or {DATA_VARIABLE}) at the "
                             "folder that holds the DiLiGenT objects")
    if peer is None:
        raise BenchmarkError(f"say where the peer's RobustPhotometricStereo files are: --peer DIR or {PEER_VARIABLE}=DIR")
    absent = [f for f in ("rps.py", "rpsnumerics.py", "psutil.py") if not (Path(peer) / f).is_file()]
    if absent:
        raise BenchmarkError(f"{peer} has no {', '.join(absent)}: point --peer (or {PEER_VARIABLE}) at the folder "
                             "of the RobustPhotometricStereo code")


def solve_peer(python, peer, grey, lights, solvers):
    """The peer's normals per solver and the seconds of each solve: grey (N, P) float32, lights (N, 3)."""
    with tempfile.TemporaryDirectory(prefix="glossscan-peer-") as folder:
        np.save(Path(folder) / "M.npy", np.ascontiguousarray(grey.T, dtype=np.float64))
        np.save(Path(folder) / "L.npy", np.ascontiguousarray(np.asarray(lights, np.float64).T))
        (Path(folder) / "worker.py").write_text(WORKER)
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
        done = subprocess.run([str(python), "-s", str(Path(folder) / "worker.py"), str(Path(peer).resolve()), folder,
                               str(REPEATS), *[PEER_SOLVERS[s] for s in solvers]], capture_output=True, text=True, env=env)
        if done.returncode != 0:
            why = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise BenchmarkError(f"the peer's solvers failed in {python} (exit status {done.returncode}): {why}")
        report = json.loads(done.stdout.strip().splitlines()[-1])
        normals = {s: np.load(Path(folder) / f"normal-{PEER_SOLVERS[s]}.npy") for s in solvers}
    return normals, {s: report["seconds"][PEER_SOLVERS[s]] for s in solvers}, {
        "numpy": report["numpy"], "scikit-learn": report["scikit-learn"]}


def timed(solve, images, lights, valid):
    """(result, seconds): the fastest of REPEATS calls after a warm-up one (numba's cache, page faults)."""
    result = solve(images, lights, valid)
    best = np.inf
    for _ in range(REPEATS):
        t = time.perf_counter()
        result = solve(images, lights, valid)
        best = min(best, time.perf_counter() - t)
    return result, best


def row(name, method, implementation, sample, err, pixels, seconds, lights):
    return {"object": name, "method": method, "implementation": implementation, "sample": sample,
            "mean_deg": float(np.mean(err)), "median_deg": float(np.median(err)), "pixels": int(pixels),
            "seconds": float(seconds), "kpx_per_s": float(pixels / seconds / 1e3), "lights": int(lights)}


def print_table(name, rows):
    print(f"\n### {name}\n")
    print("| method | pixels | mean ° | seconds | kpx/s |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {label(r)} | {r['pixels']} | {r['mean_deg']:.2f} | {r['seconds']:.3f} | {r['kpx_per_s']:.2f} |",
              flush=True)


def label(r):
    who = "peer" if r["implementation"] == "peer" else "GlossScan"
    return f"{who} {r['method']}" + (", whole mask" if r["sample"] == "mask" else "")


def run(root, peer, peer_venv=PEER_VENV, peer_pixels=PEER_PIXELS, objects=OBJECTS, solvers=DEFAULT_SOLVERS,
        seed=SEED):
    """Measure every object; print a markdown table per object and return the rows (dicts).

    Raises BenchmarkError (one line) when the data or the peer's folder is missing or its
    environment cannot be made. ``peer_pixels`` ≤ 0 hands the peer the whole mask.
    """
    check_inputs(root, peer, objects)
    python = peer_python(peer_venv)
    rows = []
    for name in objects:
        raw, lights, intensities, truth = load(Path(root) / f"{name}PNG")
        images, valid = as_images(raw, intensities, 16)
        total = truth.shape[0]
        count = total if peer_pixels <= 0 else min(int(peer_pixels), total)
        pick = np.sort(np.random.default_rng(seed).choice(total, count, replace=False))
        part_images, part_valid, part_truth = images[:, pick], valid[:, pick], truth[pick]
        grey = grey_of(part_images)[:, :, 0]                 # (N, count): the samples every method fits
        normals, seconds, versions = solve_peer(python, peer, grey, lights, solvers)
        object_rows = [{**row(name, s, "peer", "subsample", angular_error_deg(normals[s], part_truth), count,
                              seconds[s], len(lights)), "peer_versions": versions} for s in solvers]
        for sample, (imgs, vld, tru) in (("subsample", (part_images, part_valid, part_truth)),
                                         ("mask", (images, valid, truth))):
            for method, solve, use_valid in (("least squares", least_squares, False), ("robust", robust, True)):
                result, secs = timed(solve, imgs, lights, vld if use_valid else None)
                object_rows.append(row(name, method, "glossscan", sample,
                                       angular_error_deg(result.normal[:, 0], tru), tru.shape[0], secs, len(lights)))
        print_table(name, object_rows)
        rows += object_rows
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=data_root(),
                        help=f"the DiLiGenT folder (holding ballPNG/, bearPNG/); default ${DATA_VARIABLE}")
    parser.add_argument("--peer", type=Path, default=peer_root(),
                        help=f"the RobustPhotometricStereo folder (holding rps.py); default ${PEER_VARIABLE}")
    parser.add_argument("--peer-venv", type=Path, default=PEER_VENV,
                        help="the peer's virtual environment, made once (default out/peer-venv)")
    parser.add_argument("--peer-pixels", type=int, default=PEER_PIXELS,
                        help=f"pixels of each mask that every method solves side by side (default {PEER_PIXELS}; "
                             "0: the whole mask, slow for the peer's L1)")
    parser.add_argument("--objects", default=",".join(OBJECTS), help="comma-separated, of " + ", ".join(OBJECTS))
    parser.add_argument("--peer-solvers", default=",".join(DEFAULT_SOLVERS),
                        help="the peer's solvers, comma-separated, of " + ", ".join(PEER_SOLVERS)
                        + " (SBL is as slow as L1)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the rows as JSON to PATH (atomically)")
    args = parser.parse_args()
    objects = [o for o in args.objects.split(",") if o]
    unknown = [o for o in objects if o not in OBJECTS]
    if unknown or not objects:
        parser.error(f"unknown object {', '.join(unknown) or '(none given)'}; choose from {', '.join(OBJECTS)}")
    solvers = [s for s in args.peer_solvers.upper().split(",") if s]
    if not solvers or any(s not in PEER_SOLVERS for s in solvers):
        parser.error(f"unknown peer solver in {args.peer_solvers!r}; choose from {', '.join(PEER_SOLVERS)}")
    started = time.perf_counter()
    try:
        rows = run(args.root, args.peer, args.peer_venv, args.peer_pixels, objects, solvers)
    except BenchmarkError as exc:
        print(f"peer.py: {exc}", file=sys.stderr)
        sys.exit(2)
    source = Path(args.peer) / "SOURCE"
    if args.json is not None:
        from glossscan_core.imageio import atomic_write_text
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps({
            "benchmark": "peer", "objects": objects, "rows": rows, "peer_pixels": args.peer_pixels, "seed": SEED,
            "peer_solvers": solvers,
            "threads": thread_count(), "peer_source": source.read_text().strip() if source.is_file() else None,
            "seconds": round(time.perf_counter() - started, 1),
            "command": ["python", "benchmarks/peer.py", *sys.argv[1:]]}, indent=1) + "\n")


if __name__ == "__main__":
    main()
