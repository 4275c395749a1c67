"""The ``glossscan`` command line: one subcommand per task (``glossscan --help`` lists them)."""
import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from .errors import GlossScanError, SessionError, one_line, printable

DEMO_MARKER = ".glossscan-demo"


def _progress(quiet):
    if quiet:
        return lambda message: None
    return lambda message: print(f"  {message}", file=sys.stderr, flush=True)


def cmd_reconstruct(args):
    from .reconstruct import reconstruct
    from .reconstruct.tiles import parse_memory
    report = reconstruct(args.session, args.out, method=args.method, force=args.force, window=args.window,
                         max_regions=args.max_regions, progress=_progress(args.quiet),
                         joint_refinement=not args.no_joint_refinement,
                         max_memory=None if args.max_memory is None else parse_memory(args.max_memory),
                         band_rows=args.band_rows)
    print(summarise_report(report))
    return 0


def cmd_batch(args):
    """Every session below SESSIONS_DIR reconstructed on Dask; exit status 0 when every sheet is done
    or skipped, 1 when any failed (the batch report says which and why)."""
    from .batch import REPORT_MD, ProgressDisplay, run_batch
    from .reconstruct.tiles import parse_memory
    display = None if args.quiet else ProgressDisplay()
    report = run_batch(args.sessions, args.out, scheduler=args.scheduler, workers=args.workers,
                       threads_per_worker=args.threads_per_worker, method=args.method,
                       joint_refinement=not args.no_joint_refinement, retries=args.retries, display=display,
                       max_memory=None if args.max_memory is None else parse_memory(args.max_memory),
                       band_rows=args.band_rows)
    t = report["totals"]
    for sheet in report["sheets"]:
        if sheet["status"] == "failed":
            print(f"glossscan: failed {sheet['sheet']}: {sheet['error']}", file=sys.stderr, flush=True)
    print(f"{t['sheets']} sheets: {t['done']} done, {t['skipped']} skipped, {t['failed']} failed in "
          f"{report['wall_s']:.1f} s; report: {Path(report['maps_dir']) / REPORT_MD}")
    return 1 if t["failed"] or t["not run"] else 0


def cmd_simulate(args):
    from .study import SETUPS, simulate
    results = simulate(args.out, seed=args.seed, quick=args.quick, force=args.force, progress=_progress(args.quiet))
    for key, _, _, label, _ in SETUPS:
        eight = results["summary"][key].get("8bit")
        print(f"{label}: " + ("not available" if eight is None else
                               f"mean {eight['mean_deg']:.2f}°, max {eight['max_deg']:.2f}° (8 bit)"))
    print(f"wrote {Path(args.out) / 'report.md'}")
    return 0


def cmd_info(args):
    """What a session holds, the method and registration ``reconstruct`` would use, and every problem
    (one line each, on stdout); with any problem, one error line on stderr and exit status 2."""
    from .normals import plan_reconstruction
    from .session import check_session, describe_session, load_session, one_line_each
    problems = check_session(args.session)
    if not problems:
        try:
            plan = plan_reconstruction(load_session(args.session))
        except GlossScanError as exc:
            problems.append(str(exc))
        else:
            print(describe_session(plan.scan))
            print(one_line_each([f"method auto: {plan.method} ({plan.reason})",
                                 *plan.registration.describe(plan.scan)]))
    if not problems:
        return 0
    print(one_line_each([f"problem: {p}" for p in problems]), flush=True)
    count = f"{len(problems)} problems" if len(problems) > 1 else "a problem"
    raise SessionError(f"{args.session} has {count} (listed above); fix them before reconstructing")


def cmd_synth(args):
    from .outputs import write_folder
    from .synthetic import synthetic_sheet, write_synthetic_session

    def fill(folder):
        maps = synthetic_sheet(args.kind, (args.size, args.size), args.dpi, seed=args.seed)
        write_synthetic_session(maps, folder, args.geometry, args.bit_depth, seed=args.seed, file_format=args.format)
    out = write_folder(args.out, fill)
    print(f"wrote a simulated {args.geometry} scan of a {args.kind!r} sheet to {out}")
    return 0


def cmd_relight(args):
    from .imageio import write_png16
    from .outputs import check_output, writing
    from .relight import load_maps, relight, to_display
    check = dict(kind="file", force=args.force, inputs=[("the map set", args.maps)])
    out = check_output(args.out, **check)
    albedo, normal, sigma, k = load_maps(args.maps)
    light = None
    if args.illuminant:  # albedo texture and light colour for the chosen illuminant
        from .colorimetry.relight import albedo_under_illuminant
        albedo, light = albedo_under_illuminant(args.maps, args.illuminant, args.adaptation)
    image = relight(albedo, normal, sigma, k, args.elevation, args.azimuth)
    if light is not None:
        image = image * light.astype(np.float32)
    with writing(check_output(out, **check)):   # checked again: a file may have appeared meanwhile
        write_png16(out, to_display(image))
    print(f"wrote {out}" + (f" (illuminant {args.illuminant}, light RGB {np.round(light, 4).tolist()})"
                            if light is not None else ""))
    return 0


# --------------------------------------------------------------------------- colour
def _corners(text):
    try:
        values = [float(v) for v in text.replace(";", ",").split(",")]
    except ValueError:
        values = []
    if len(values) != 8:
        raise argparse.ArgumentTypeError("give 8 numbers x1,y1,x2,y2,x3,y3,x4,y4: the pixel centres of the "
                                         "patches top left, top right, bottom right, bottom left")
    return np.array(values).reshape(4, 2)


def cmd_characterise(args):
    from .colorimetry.correction import CORRECTION_FILE, characterise, write_correction
    result = characterise(args.session, corners=args.corners, method=args.method, reference=args.reference,
                          pass_index=args.pass_index)
    print(f"chart located from {result.located}; correction {args.method} to CIE XYZ (D65); ΔE2000 per patch:")
    print(result.table())
    targets = [Path(args.out) if args.out else Path(args.session) / CORRECTION_FILE]
    if args.attach:
        targets.append(Path(args.attach) / CORRECTION_FILE)
    for target in targets:
        write_correction(target, result.correction, force=args.force)
        print(f"wrote {target}")
    return 0


def cmd_spectral(args):
    from .colorimetry.wiener import spectral_maps
    report = spectral_maps(args.session, args.out, normal=args.normals, space=args.space, force=args.force)
    print(f"{len(report['bands'])} bands → spectral reflectance {report['wavelengths_nm'][0]:g}–"
          f"{report['wavelengths_nm'][-1]:g} nm: {', '.join(report['files'])} in {args.out}")
    return 0


def cmd_synth_chart(args):
    from .outputs import write_folder
    from .synthetic import CHART_LAMPS, write_chart_session
    lamps = CHART_LAMPS if args.multiband else CHART_LAMPS[:1]
    out = write_folder(args.out, lambda folder: write_chart_session(folder, dpi=args.dpi, lamps=lamps, seed=args.seed,
                                                                    angle_deg=args.angle))
    print(f"wrote a simulated scan of a ColorChecker ({len(lamps)} lamp pass(es): {', '.join(lamps)}) to {out}")
    return 0


def cmd_illuminants(args):
    from .colorimetry.spectra import illuminant_names
    print("\n".join(illuminant_names()))
    return 0


def cmd_demo(args):
    """The main job on the built-in default: simulate a scan, reconstruct, relight, compare."""
    from .outputs import claim_output, writing
    with claim_output(args.out, force=args.force, replaceable=lambda folder: (folder / DEMO_MARKER).exists(),
                      what="the demo folder", progress=_progress(args.quiet)) as output:
        staged = output.staging()   # an earlier demo replaced by an empty one, marked, in one step
        with writing(output.path):
            (staged / DEMO_MARKER).write_text("made by glossscan demo; --force may replace this folder\n")
        output.publish(staged)
        return _demo(args, output.path)


def _demo(args, out):
    from .geometry import angular_error_deg
    from .imageio import write_png16
    from .outputs import write_folder, writing
    from .reconstruct import reconstruct
    from .relight import load_maps, relight, to_display
    from .synthetic import synthetic_sheet, write_synthetic_session
    t0 = time.perf_counter()
    truth = synthetic_sheet(args.kind, (args.size, args.size), args.dpi, seed=args.seed)
    session = write_folder(out / "session", lambda folder: write_synthetic_session(truth, folder, "three-light", 16,
                                                                                   seed=args.seed))
    print(f"1. simulated a three-light scan of a {args.size}×{args.size} px {args.kind!r} sheet: {session}")
    report = reconstruct(session, out / "maps", progress=_progress(args.quiet))
    print(f"2. reconstructed the maps: {out / 'maps'}")
    albedo, normal, sigma, k = load_maps(out / "maps")
    lit = relight(albedo, normal, sigma, k, args.elevation, args.azimuth)
    reference = relight(truth.albedo, truth.normal, truth.sigma, truth.k, args.elevation, args.azimuth)
    with writing(out):
        write_png16(out / "relit.png", to_display(lit))
        write_png16(out / "relit_truth.png", to_display(reference))
    psnr = 10 * np.log10(1.0 / np.mean((np.clip(lit, 0, 1) - np.clip(reference, 0, 1)) ** 2))
    print(f"3. relit under a light at elevation {args.elevation}°, azimuth {args.azimuth}°: {out / 'relit.png'}")
    err = angular_error_deg(normal, truth.normal)
    print(summarise_report(report))
    print("compared with the true maps:")
    print(f"  normal error      mean {err.mean():.2f}°  p95 {np.percentile(err, 95):.2f}°  max {err.max():.2f}°")
    print(f"  albedo error      mean {np.abs(albedo - truth.albedo).mean():.4f} (reflectance)")
    if sigma is not None:
        for name, est, true in (("σ", sigma, truth.sigma), ("k", k, truth.k)):
            rel = np.abs(est / true - 1)
            print(f"  {name} per pixel       median relative error {np.median(rel):.1%}, p95 {np.percentile(rel, 95):.1%}")
    print(f"  relit PSNR        {psnr:.1f} dB against the true sheet under the same light")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def summarise_report(report):
    """A few lines of a reconstruct report for the terminal."""
    lines = [f"method: {report['method']} ({report['method_reason']})",
             f"size: {report['size_px'][0]}×{report['size_px'][1]} px = "
             f"{report['size_mm'][0]:.1f}×{report['size_mm'][1]:.1f} mm at {report['dpi']:g} dpi",
             "clipped pixels: " + ", ".join(f"{f} {n}" for f, n in report["clipped_pixels"].items())]
    def number(value, digits=4):
        return "n/a" if value is None else f"{value:.{digits}f}"

    for r in report["regions"]:
        line = f"region {r['label']}: {r['pixels']} px, albedo {r['albedo_mean']}"
        if "sigma" in r:
            line += (f", σ {number(r['sigma'])} rad, k {number(r['k'])} (paper's linear fit σ "
                     f"{number(r['sigma_linear'])}, k {number(r['k_linear'])}; confidence "
                     f"{number(r['confidence'], 2)})" if not r["matte"] else ", matte")
        lines.append(line)
    lines += [f"warning: {w}" for w in report.get("warnings", ())]
    if report.get("gloss") is None:
        lines.append("gloss: no specular (reflector) pass, σ and k not estimated")
    lines.append(f"time: {report['timings_s']['total']:.2f} s")
    return "\n".join(lines)


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line, as every other error is (the usage is in --help)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def build_parser():
    from .normals import METHODS
    from .scanner import FORWARD_MODEL_SHEETS, GEOMETRIES
    parser = OneLineParser(prog="glossscan", description="Flat-bed gloss scanning: passes in, maps out.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("reconstruct", help="estimate the maps of a session folder")
    p.add_argument("session", help="session folder holding session.json")
    p.add_argument("--out", required=True, help="output folder (must not exist or be empty, unless --force)")
    p.add_argument("--method", default="auto", choices=METHODS)
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--window", type=int, default=31,
                   help="window of the per-pixel gloss fit: an odd number of pixels, 3–1001 (default 31)")
    p.add_argument("--max-regions", type=int, default=6, help="most colour regions for the per-region gloss fit")
    p.add_argument("--no-joint-refinement", action="store_true",
                   help="keep the photometric-stereo normals (skip refitting them with the specular lobe)")
    p.add_argument("--max-memory", metavar="SIZE",
                   help="memory the run may use, e.g. 4G (default: what the machine has free); a sheet larger "
                        "than 4 Mpx is reconstructed in bands of rows sized to fit it")
    p.add_argument("--band-rows", type=int, metavar="N", help="rows per band of a large sheet (default: from --max-memory)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("batch", help="reconstruct every session below a folder on Dask (resumable)",
                       description="Reconstruct every session folder below SESSIONS_DIR into MAPS_DIR/<its path "
                       "relative to SESSIONS_DIR> on a Dask cluster; sheets already done with the same inputs and "
                       "options are skipped. Exit status 0: every sheet done or skipped; 1: some failed "
                       "(MAPS_DIR/batch-report.md says why); 2: the batch could not run.")
    p.add_argument("sessions", metavar="SESSIONS_DIR", help="folder holding session folders, at any depth")
    p.add_argument("--out", required=True, metavar="MAPS_DIR", help="folder for the map sets and the batch report")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing dask.distributed scheduler, e.g. tcp://host:8786 (default: a local cluster)")
    p.add_argument("--workers", type=int, metavar="N", help="local cluster: worker processes (default: one per core)")
    p.add_argument("--threads-per-worker", type=int, default=1, metavar="T",
                   help="local cluster: sheets at once per worker (default 1)")
    p.add_argument("--method", default="auto", choices=METHODS)
    p.add_argument("--no-joint-refinement", action="store_true",
                   help="keep the photometric-stereo normals (skip refitting them with the specular lobe)")
    p.add_argument("--retries", type=int, default=3, metavar="R",
                   help="reruns of a sheet whose worker died or whose task failed unexpectedly (default 3)")
    p.add_argument("--max-memory", metavar="SIZE",
                   help="memory each sheet's reconstruct may use, e.g. 4G (default: what its machine has free)")
    p.add_argument("--band-rows", type=int, metavar="N", help="rows per band of a sheet above 4 Mpx")
    p.add_argument("--quiet", action="store_true", help="no progress, only the summary and failures")
    p.set_defaults(func=cmd_batch)

    p = sub.add_parser("info", help="print what a session holds and anything wrong with it")
    p.add_argument("session")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("synth", help="write a simulated scan of a synthetic sheet (forward model)")
    p.add_argument("--out", required=True)
    p.add_argument("--kind", default="bumps", choices=FORWARD_MODEL_SHEETS)
    p.add_argument("--geometry", default="three-light", choices=list(GEOMETRIES))
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--dpi", type=float, default=300.0)
    p.add_argument("--bit-depth", type=int, default=16, choices=(8, 16))
    p.add_argument("--format", default="png", choices=("png", "tiff"))
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("relight", help="render a map set under a directional light")
    p.add_argument("maps", help="a reconstruct output folder")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--elevation", type=float, default=30.0, help="degrees above the sheet")
    p.add_argument("--azimuth", type=float, default=45.0, help="degrees from +x toward +y (up the image)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--illuminant", help="light the sheet by this illuminant: A, D50, D65, FL1-FL12, LED-B1-LED-V2, "
                   "... (`glossscan illuminants`) or an SPD CSV file of wavelength,value lines")
    p.add_argument("--adaptation", help="chromatic adaptation to D65 (CAT02, Bradford, CAT16, ...); default none")
    p.set_defaults(func=cmd_relight)

    p = sub.add_parser("characterise", help="fit a colour correction from a scan of a ColorChecker")
    p.add_argument("session", help="session folder holding the chart scan")
    p.add_argument("--corners", type=_corners, help="x1,y1,...,x4,y4: pixel centres of the corner patches (top left "
                   "'dark skin', top right, bottom right 'black', bottom left 'white'); default: found automatically")
    p.add_argument("--method", default="root-polynomial",
                   help="matrix, root-polynomial or root-polynomial-3 (colorimetry.correction.METHODS)")
    p.add_argument("--reference", default="BabelColor Average", help="chart reference data in colour-science")
    p.add_argument("--pass", dest="pass_index", type=int, help="index of the pass to measure (default: first diffuse)")
    p.add_argument("--out", help="correction file to write (default SESSION/colour_correction.json)")
    p.add_argument("--attach", help="also store the correction with this session (its colour_correction.json)")
    p.add_argument("--force", action="store_true", help="replace existing correction files")
    p.set_defaults(func=cmd_characterise)

    p = sub.add_parser("spectral", help="per-pixel spectral reflectance from a multi-band session")
    p.add_argument("session")
    p.add_argument("--out", required=True, help="folder for spectral.exr and rho_spectral.exr (may be a map set)")
    p.add_argument("--normals", help="normal map (a map set's n_xyz.exr) to remove shading (default: the sheet is flat)")
    p.add_argument("--space", default="rec709", choices=("rec709", "acescg"))
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_spectral)

    p = sub.add_parser("synth-chart", help="write a simulated scan of a ColorChecker")
    p.add_argument("--out", required=True)
    p.add_argument("--dpi", type=float, default=30.0)
    p.add_argument("--angle", type=float, default=2.0, help="degrees the chart is turned on the platen")
    p.add_argument("--multiband", action="store_true", help="three lamp passes (9 bands) instead of one")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_synth_chart)

    p = sub.add_parser("illuminants", help="list the illuminant names --illuminant accepts")
    p.set_defaults(func=cmd_illuminants)

    p = sub.add_parser("simulate", help="the paper's §5 simulation study: Table 1, Figures 6 and 7, Table 2")
    p.add_argument("--out", required=True, help="folder for report.md, results.json and the figures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a small study (32 px, fewer cases), for tests")
    p.add_argument("--force", action="store_true", help="replace the files of an earlier study in --out")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("demo", help="the main job on the built-in default sheet: simulate, reconstruct, relight")
    p.add_argument("--out", default="out/demo")
    p.add_argument("--kind", default="print", choices=FORWARD_MODEL_SHEETS)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--dpi", type=float, default=300.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--elevation", type=float, default=30.0)
    p.add_argument("--azimuth", type=float, default=45.0)
    p.add_argument("--force", action="store_true", help="replace an earlier demo folder")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_demo)

    from .acquisition.cli_scan import add_scan_parser  # glossscan scan run|resume|status|devices|import
    add_scan_parser(sub)
    return parser


#: what to do about an OSError, by errno name
_OS_ADVICE = {
    "ENOSPC": "free some space on that disk or choose a folder on another one",
    "EDQUOT": "free some of your disk quota or choose a folder on another disk",
    "EFBIG": "the file is larger than this file system or your limits allow; choose another folder",
    "EROFS": "that file system is read-only; choose a folder on a writable disk",
    "EACCES": "check the permissions of that file and its folders, or choose another place",
    "EPERM": "check the permissions of that file and its folders, or choose another place",
    "ENAMETOOLONG": "choose a shorter name (at most 255 bytes a name, 4096 a path)",
    "ENOTDIR": "a part of that path is a file, not a folder; choose another path",
    "EISDIR": "that is a folder; give the name of a file",
    "ENOENT": "check that the path and its parent folders exist",
    "EEXIST": "something is already there; choose another name",
    "ENOTEMPTY": "that folder is not empty; choose another one",
    "ELOOP": "that path runs through a loop of symbolic links; fix the links or choose another path",
    "EXDEV": "input and output are on different file systems; choose an output folder on the same disk",
    "EMFILE": "too many files are open; close other programs or raise the limit (ulimit -n)",
    "EIO": "the disk or device reported an input/output error; check it and try again",
    "EBUSY": "the file or folder is in use (a mount point?); choose another one",
}


def _fail(message) -> int:
    print(f"glossscan: error: {one_line(message)}", file=sys.stderr, flush=True)
    return 2


def os_error_message(exc: OSError) -> str:
    """What went wrong with which path, in words, and what to do (for an OSError no layer turned into a
    GlossScanError: disk full, read-only file system, permissions, a name too long, …)."""
    import errno
    name = errno.errorcode.get(exc.errno, "")
    text = exc.strerror or (os.strerror(exc.errno) if exc.errno else str(exc) or type(exc).__name__)
    paths = [os.fsdecode(p) for p in (exc.filename, exc.filename2) if p is not None]
    where = " → ".join(f"'{printable(p, 200)}'" for p in paths)
    advice = _OS_ADVICE.get(name, "check the path and the disk, then try again")
    return f"{where + ': ' if where else ''}{text}{f' ({name})' if name else ''}; {advice}"


def _input_size(args) -> str:
    """The size on disk of the command's input folder or file, for an out-of-memory message."""
    for key in ("session", "maps"):
        value = getattr(args, key, None)
        if not value:
            continue
        try:
            path = Path(value)
            files = [path] if path.is_file() else [p for p in path.iterdir() if p.is_file()]
            total = sum(os.stat(p).st_size for p in files)
        except (OSError, ValueError):
            return f"of {value}"
        return f"with {value} ({len(files)} file(s), {total / 1e6:.1f} MB on disk)"
    return "for this input"


def _quiet_libraries() -> None:
    """Only our own messages on stderr: the libraries' Python warnings (numpy, tifffile, OpenEXR,
    colour-science, numba) and log records are not shown. ``python -W …`` or ``PYTHONWARNINGS``
    still choose which warnings to see."""
    import logging
    import warnings
    if not sys.warnoptions:
        warnings.simplefilter("ignore")
    logging.getLogger().addHandler(logging.NullHandler())   # no "last resort" printing of records
    for stream in (sys.stdout, sys.stderr):     # a file name that is not valid UTF-8 prints escaped
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")


def main(argv=None):
    """Run the command of ``argv``; returns the exit status. Every failure that is the input's or the
    machine's (a GlossScanError, an OSError, running out of memory) is one line on stderr and status 2;
    Ctrl-C is status 130. Anything else is a bug and keeps its traceback."""
    _quiet_libraries()
    args = None
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except GlossScanError as exc:
        return _fail(exc)
    except BrokenPipeError:       # glossscan info … | head: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:
        return _fail(os_error_message(exc))
    except MemoryError:
        return _fail(f"ran out of memory {_input_size(args)}; try a smaller input (fewer pixels: a lower dpi "
                     "or a crop) or a machine with more memory")
    except KeyboardInterrupt:
        print("glossscan: interrupted", file=sys.stderr, flush=True)
        return 130


if __name__ == "__main__":
    sys.exit(main())
