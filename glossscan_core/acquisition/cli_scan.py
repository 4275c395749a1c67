"""``glossscan scan ...``: run, resume, inspect and import acquisition sessions from the terminal."""

from __future__ import annotations

import functools
import json
import math
import signal
import sys
import threading
from pathlib import Path

from ..errors import AcquisitionError, ScanPlanError, printable

__all__ = ["add_scan_parser"]


def _area(text: str):
    try:
        parts = tuple(float(v) for v in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 4 or not all(math.isfinite(v) for v in parts) or min(parts[:2]) < 0 or min(parts[2:]) <= 0:
        raise ScanPlanError(f"--area {text!r} must be LEFT,TOP,WIDTH,HEIGHT in millimetres (left and top ≥ 0, "
                            "width and height > 0), e.g. 0,0,100,80")
    return parts


def _device_options(items) -> dict:
    """--device-option NAME=VALUE pairs as the plan's extra device options (SANE option names)."""
    out = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        name = name.strip().lstrip("-")
        if not sep or not name or not name.replace("-", "").isalnum():
            raise ScanPlanError(f"--device-option {item!r} must be NAME=VALUE with a device option's name, "
                                "e.g. test-picture=Grid (see `scanimage -d DEVICE -A`)")
        out[name] = value
    return out


def _number(value, option: str, low: float, high: float):
    """``value`` (None passes) if it is finite and within [low, high], else ScanPlanError."""
    if value is not None and not (math.isfinite(value) and low <= value <= high):
        raise ScanPlanError(f"{option} {value:g} must lie in {low:g}..{high:g}")
    return value


def _edge(command):
    """Run a scan command so that file system errors end as one-line acquisition errors."""
    @functools.wraps(command)
    def run(args):
        try:
            return command(args)
        except OSError as exc:
            where = f"{printable(exc.filename)}: " if exc.filename else ""
            raise AcquisitionError(f"{where}{exc.strerror or exc}; check the folder and the disk, then run the "
                                   "command again (a scan session stays resumable)") from exc
    return run


def _backend(args):
    from .backends import make_backend
    _number(args.seconds_per_pass, "--seconds-per-pass", 0, 3600)
    _number(args.placement_error, "--placement-error", 0, 1000)
    _number(args.scale_error, "--scale-error", 0, 0.1)
    if args.backend == "simulated":
        return make_backend({"backend": "simulated", "kind": args.kind, "size_px": [args.size, args.size],
                             "seed": args.seed, "seconds_per_pass": args.seconds_per_pass,
                             "margin_px": args.margin, "placement_px": args.placement_error,
                             "scale_error": args.scale_error})
    config = {"backend": args.backend, "engine": args.engine}
    if args.device:
        config["device"] = args.device
    if args.sane_config:
        config["config_dir"] = str(Path(args.sane_config).resolve())
    return make_backend(config)


def _lights(args, backend):
    from .manual import ManualLights, cli_prompt
    from .runner import Lights
    if args.lamps == "manual":
        return ManualLights(cli_prompt)
    if args.lamps == "usb":
        from .lamps import LampController, ControllerLights
        return ControllerLights(LampController.open(vid=args.lamp_vid, pid=args.lamp_pid))
    return Lights()


class _Printer:
    """Progress on one stderr line per pass (nothing with --quiet); ``done()`` ends the last line."""

    def __init__(self, quiet: bool):
        self.quiet, self.last = quiet, None

    def __call__(self, p):
        key = (p.step, p.kind)
        end = "\n" if key != self.last and self.last is not None else ""
        self.last = key
        sys.stderr.write(f"{end}\r  {p}    ")
        sys.stderr.flush()

    def callback(self):
        return None if self.quiet else self

    def done(self):
        if self.last is not None:
            sys.stderr.write("\n")
            self.last = None


def _with_cancel(fn, printer: _Printer):
    """Run fn(cancel) with Ctrl-C setting the cancel event (the session stays resumable)."""
    cancel = threading.Event()
    previous = signal.getsignal(signal.SIGINT)

    def on_sigint(signum, frame):
        cancel.set()
    try:
        signal.signal(signal.SIGINT, on_sigint)
    except ValueError:  # not the main thread
        pass
    try:
        return fn(cancel)
    finally:
        try:
            signal.signal(signal.SIGINT, previous)
        except ValueError:
            pass
        printer.done()


@_edge
def cmd_scan_run(args):
    from .manual import cli_prompt
    from .plan import load_plan, plan_from_geometry
    from .runner import run_session, session_folder
    session_folder(args.out, must_exist=False)
    if args.plan:
        plan = load_plan(args.plan)
    else:
        plan = plan_from_geometry(args.geometry, args.dpi, args.bit_depth, device=args.device or "",
                                  area_mm=_area(args.area) if args.area else None, rotations=args.rotations,
                                  external=not args.scanner_lamp_only, dark=not args.no_dark,
                                  white=not args.no_white, drift=not args.no_drift,
                                  white_reflectance=args.white_reflectance,
                                  extra=_device_options(args.device_option))
    if args.print_plan:
        print(json.dumps(plan.to_json(), indent=2))
        return 0
    backend = _backend(args)
    prompt = None if args.yes else cli_prompt
    lights = _lights(args, backend)
    printer = _Printer(args.quiet)
    out = _with_cancel(lambda cancel: run_session(args.out, plan, backend, lights, prompt, printer.callback(),
                                                  cancel), printer)
    print(f"session written: {out} ({len(plan.steps())} scans); reconstruct it with "
          f"`glossscan reconstruct {out} --out MAPS`")
    _print_registration(out)
    return 0


def _print_registration(folder):
    """The registration of every pass to the first, as stored in session.json."""
    from ..session import load_session
    session = load_session(folder)
    for p in session.passes[1:]:
        r = p.registration
        if r:
            print(f"  {p.file.name}: registered to {r['reference']}, shift ({r['shift_row_px']:+.3f}, "
                  f"{r['shift_col_px']:+.3f}) px, scale {r['scale_row']:.5f} × {r['scale_col']:.5f}, "
                  f"feature correlation {r.get('feature_correlation', float('nan')):.3f}"
                  + (f" ({r['method']} features)" if "method" in r else ""))
    for name, why in session.document.get("metadata", {}).get("registration", {}).get("unregistered", {}).items():
        print(f"  {name}: {why}")


@_edge
def cmd_scan_resume(args):
    from .manual import cli_prompt
    from .repair import RepairError
    from .runner import resume_session, session_state
    if not args.repair and session_state(args.session)["complete"]:   # no lamps opened for nothing
        print(f"{args.session} is complete: nothing to resume", file=sys.stderr)
        return 0
    prompt = None if args.yes else cli_prompt
    printer = _Printer(args.quiet)
    said = []

    def notify(line):
        said.append(line)
        print(line, file=sys.stderr)
    try:
        out = _with_cancel(lambda cancel: resume_session(args.session, None, _lights(args, None), prompt,
                                                         printer.callback(), cancel, repair=args.repair,
                                                         notify=notify), printer)
    except RepairError as exc:   # one line per thing that cannot be recovered
        for problem in exc.problems:
            print(f"glossscan: error: cannot recover {problem}", file=sys.stderr)
        return 2
    if said and said[-1].endswith("nothing to resume"):
        return 0
    print(f"session written: {out}")
    _print_registration(out)
    return 0


@_edge
def cmd_scan_status(args):
    from .runner import session_state
    state = session_state(args.session)
    steps = {s.index: s for s in state["plan"].steps()}
    print(f"{args.session}: backend {state['backend'].get('backend')}, {len(steps)} scans, "
          f"{len(state['done'])} done, {len(state['pending'])} pending, "
          f"{'complete' if state['complete'] else 'not complete (glossscan scan resume)'}")
    for i in state["pending"]:
        s = steps[i]
        print(f"  pending: step {i + 1} {s.kind} {s.file} ({state['plan'].lights[s.light].name})")
    return 0


def cmd_scan_devices(args):
    backend = _backend(args)
    for d in backend.devices():
        print(f"{d.name}\t{d.vendor} {d.model} ({d.kind})")
        if args.capabilities:
            c = backend.capabilities(d.name)
            print(f"  dpi {c.describe_dpi()}; bit depths {', '.join(map(str, c.bit_depths))}; modes "
                  f"{', '.join(c.modes)}; area {c.area_mm[0]:g} × {c.area_mm[1]:g} mm; "
                  f"lamp-off-scan {'yes' if c.lamp_off_scan else 'no'}")
    return 0


@_edge
def cmd_scan_import(args):
    from .folder import import_folder
    _number(args.dpi, "--dpi", 1e-3, 1e6)
    _number(args.elevation, "--elevation", 0, 90)
    _number(args.azimuth, "--azimuth", -360, 360)
    out = import_folder(args.source, args.out, sidecar=args.sidecar, pattern=args.pattern, dpi=args.dpi,
                        elevation=args.elevation, azimuth=args.azimuth, white_reflectance=args.white_reflectance)
    print(f"imported into {out}")
    return 0


def add_scan_parser(sub) -> None:
    """Add ``scan`` (with run, resume, status, devices, import) to the glossscan subparsers."""
    from ..scanner import FORWARD_MODEL_SHEETS, GEOMETRIES
    from .backends import BACKENDS
    scan = sub.add_parser("scan", help="acquire a session: scanner, lamp controller, folder import, simulator")
    ssub = scan.add_subparsers(dest="scan_command", required=True)

    def backend_options(p):
        p.add_argument("--backend", default="simulated", choices=BACKENDS)
        p.add_argument("--device", default="", help="device name (e.g. a SANE name from `glossscan scan devices`)")
        p.add_argument("--kind", default="print", choices=FORWARD_MODEL_SHEETS, help="simulated sheet")
        p.add_argument("--size", type=int, default=128, help="simulated sheet size, pixels")
        p.add_argument("--seed", type=int, default=0, help="simulated sheet and noise seed")
        p.add_argument("--seconds-per-pass", type=float, default=0.0, help="simulated scan duration, seconds")
        p.add_argument("--margin", type=int, default=0, help="simulated: platen lid around the sheet, pixels")
        p.add_argument("--placement-error", type=float, default=0.0,
                       help="simulated: each pass placed off by up to this many pixels per axis")
        p.add_argument("--scale-error", type=float, default=0.0,
                       help="simulated: carriage scale error along the scan, fraction (e.g. 0.005)")
        p.add_argument("--engine", default="auto", choices=("auto", "scanimage", "python-sane"),
                       help="SANE: python-sane's arr_scan() or the scanimage program (auto: python-sane if installed)")
        p.add_argument("--sane-config", help="SANE: config folder (SANE_CONFIG_DIR), e.g. "
                       "glossscan_core/acquisition/sane-config for SANE's test device")

    def lamp_options(p):
        p.add_argument("--lamps", default="none", choices=("none", "usb", "manual"),
                       help="how external lamps are switched: not at all, the USB lamp controller, or by hand")
        p.add_argument("--lamp-vid", type=lambda v: int(v, 0), default=0x1209, help="lamp controller USB vendor id")
        p.add_argument("--lamp-pid", type=lambda v: int(v, 0), default=0x6C67, help="lamp controller USB product id")
        p.add_argument("--yes", action="store_true", help="do not ask to place the sheet/white reference")
        p.add_argument("--quiet", action="store_true")

    p = ssub.add_parser("run", help="start a session and scan its plan")
    p.add_argument("--out", required=True, help="new session folder")
    backend_options(p)
    lamp_options(p)
    p.add_argument("--plan", help="scan plan JSON (else --geometry and the options below)")
    p.add_argument("--geometry", default="three-light", choices=list(GEOMETRIES))
    p.add_argument("--rotations", action="store_true", help="rotate-and-rescan under the scanner lamp (0/90/180/270°)")
    p.add_argument("--scanner-lamp-only", action="store_true",
                   help="only the passes the scanner's own lamp lights: no external lamp, reflector "
                   "pass or dark frame (a scanner without lamp-off-scan)")
    p.add_argument("--dpi", type=float, default=300.0)
    p.add_argument("--bit-depth", type=int, default=16, choices=(8, 16))
    p.add_argument("--area", help="LEFT,TOP,WIDTH,HEIGHT on the platen, millimetres")
    p.add_argument("--white-reflectance", type=float, default=1.0)
    p.add_argument("--device-option", action="append", metavar="NAME=VALUE",
                   help="a further device option for every pass (SANE: an option of `scanimage -A`), repeatable")
    p.add_argument("--no-dark", action="store_true")
    p.add_argument("--no-white", action="store_true")
    p.add_argument("--no-drift", action="store_true")
    p.add_argument("--print-plan", action="store_true", help="print the plan as JSON and stop")
    p.set_defaults(func=cmd_scan_run)

    p = ssub.add_parser("resume", help="go on with an interrupted session")
    p.add_argument("session")
    p.add_argument("--repair", action="store_true", help="first rebuild a journal whose header is damaged, "
                   "from scan-plan.json and the scans' checksums")
    lamp_options(p)
    p.set_defaults(func=cmd_scan_resume)

    p = ssub.add_parser("status", help="which scans of a session are done and which are pending")
    p.add_argument("session")
    p.set_defaults(func=cmd_scan_status)

    p = ssub.add_parser("devices", help="list the devices of a backend")
    backend_options(p)
    p.add_argument("--capabilities", action="store_true", help="also print what each device can do")
    p.set_defaults(func=cmd_scan_devices)

    p = ssub.add_parser("import", help="import scans made with other software (one file per pass)")
    p.add_argument("source", help="folder of scans")
    p.add_argument("--out", required=True, help="new session folder")
    p.add_argument("--sidecar", help="JSON describing the passes (session.json format, paths relative to it)")
    p.add_argument("--pattern", help="file name pattern, e.g. 'scan_e{elevation}_a{azimuth}_{kind}.tif'")
    p.add_argument("--dpi", type=float)
    p.add_argument("--elevation", type=float, help="light elevation for every file, degrees")
    p.add_argument("--azimuth", type=float, help="light azimuth for every file, degrees")
    p.add_argument("--white-reflectance", type=float)
    p.set_defaults(func=cmd_scan_import)
