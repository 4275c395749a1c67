"""The SANE backend against SANE's own `test` device (sane-utils, libsane1, python-sane).

SANE_CONFIG_DIR is the repository's glossscan_core/acquisition/sane-config, whose dll.conf lists
only `test`, so no real scanner on the machine is touched.
"""

import threading
import time

import numpy as np
import pytest

from glossscan_core.acquisition import Light, ScanPlan, ScanSettings, resume_session, run_session, session_state
from glossscan_core.acquisition.journal import Journal
from glossscan_core.acquisition.sane import TEST_CONFIG_DIR, SaneBackend, parse_options
from glossscan_core.errors import ScanCancelledError, ScannerError, ScanPlanError
from glossscan_core.session import load_session

ENGINES = ["scanimage", "python-sane"]   # sane-utils and python-sane come from `make setup`
LIGHT = Light("scanner lamp", (0.0, -0.70710678, 0.70710678))


@pytest.fixture(autouse=True)
def sane_config(monkeypatch):
    monkeypatch.setenv("SANE_CONFIG_DIR", str(TEST_CONFIG_DIR))  # python-sane reads it at sane_init


def backend(engine="scanimage", **kw):
    return SaneBackend(engine=engine, config_dir=TEST_CONFIG_DIR, **kw)


def test_devices_and_capabilities_read_from_the_device():
    b = backend()
    assert [d.name for d in b.devices()] == ["test:0", "test:1"]
    caps = b.capabilities("test:0")
    assert caps.resolution_range == (1.0, 1200.0, 1.0) and caps.resolutions is None
    assert caps.bit_depths == (8, 16) and set(caps.modes) == {"Gray", "Color"}
    assert caps.area_mm == (200.0, 200.0)
    assert not caps.lamp_off_scan  # the test device has no lamp
    assert caps.options["read-return-value"]["kind"] == "list"


def test_parse_genesys_style_options():
    """Lines in the form scanimage -A prints for a genesys scanner (CanoScan LiDE family)."""
    text = """All options specific to device `genesys:libusb:001:004':
  Scan Mode:
    --mode Color|Gray|Lineart [Gray]
        Selects the scan mode.
    --depth 8|16 [8]
        Number of bits per sample.
    --resolution 4800|2400|1200|600|300|150|100|75dpi [75]
        Sets the resolution of the scanned image.
  Geometry:
    -l 0..218mm [0]
    -t 0..299mm [0]
    -x 0..218mm [218]
    -y 0..299mm [299]
  Extras:
    --lamp-off-time 0..60 [15]
        The lamp will be turned off after the given time (in minutes).
    --lamp-off-scan[=(yes|no)] [no]
        The lamp will be turned off during scan.
"""
    opts = parse_options(text)
    assert opts["resolution"]["values"] == (4800.0, 2400.0, 1200.0, 600.0, 300.0, 150.0, 100.0, 75.0)
    assert opts["lamp-off-scan"] == {"default": "no", "active": True, "unit": "", "kind": "bool", "values": ("yes", "no")}
    assert opts["-x"]["range"] == (0.0, 218.0, 0.0) and opts["-x"]["unit"] == "mm"
    assert opts["lamp-off-time"]["range"] == (0.0, 60.0, 0.0)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("depth, dtype, top", [(8, np.uint8, 255), (16, np.uint16, 65535)])
@pytest.mark.parametrize("dpi", [100, 200])
def test_scan_depth_and_geometry(engine, depth, dtype, top, dpi):
    """The test device's Grid (10 mm squares) scanned 40 × 30 mm: the size and the square edges
    follow the dpi (10 mm = 39.37 px at 100 dpi)."""
    r = backend(engine).scan(ScanSettings("test:0", dpi, depth, True, (0, 0, 40, 30), extra={"test-picture": "Grid"}), LIGHT)
    px = dpi / 25.4
    assert r.image.shape == (int(30 * px), int(40 * px), 3) and r.image.dtype == dtype and r.dpi == dpi
    assert set(np.unique(r.image)) == {0, top}
    edges = np.flatnonzero(np.diff(r.image[5, :, 0].astype(int)))
    assert np.allclose(edges, [int(10 * px * k) for k in (1, 2, 3)][:len(edges)], atol=1) and len(edges) >= 2
    assert r.metadata["engine"] == engine and r.metadata["options"]["depth"] == str(depth)


def test_grey_scan_has_one_channel():
    r = backend().scan(ScanSettings("test:0", 50, 16, False, (0, 0, 20, 20), extra={"test-picture": "Solid white"}), LIGHT)
    assert r.image.shape == (39, 39, 1) and (r.image == 65535).all()


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("status, words", [("SANE_STATUS_COVER_OPEN", "close the lid"),
                                           ("SANE_STATUS_JAMMED", "jammed"),
                                           ("SANE_STATUS_IO_ERROR", "cable")])
def test_injected_errors(engine, status, words):
    b = backend(engine)
    with pytest.raises(ScannerError, match=words):
        b.scan(ScanSettings("test:0", 100, 16, True, (0, 0, 20, 10), extra={"read-return-value": status}), LIGHT)


def test_cancel_mid_scan_stops_scanimage():
    """50 × 50 mm with a 0.2 s delay per buffer takes ≈ 0.8 s (measured); cancelled after the
    first lines, scanimage is told to stop (SIGINT → sane_cancel) before the image is complete."""
    cancel, seen = threading.Event(), []

    def progress(lines, total):
        seen.append((lines, total))
        if lines:
            cancel.set()
    with pytest.raises(ScanCancelledError):
        backend().scan(ScanSettings("test:0", 100, 16, True, (0, 0, 50, 50),
                                    extra={"read-delay": True, "read-delay-duration": 200000}), LIGHT,
                       progress=progress, cancel=cancel)
    assert seen and 0 < seen[-1][0] < seen[-1][1] == 196  # stopped before the last of 196 lines


def test_cancel_mid_scan_stops_python_sane():
    """The same slow scan through python-sane: a watcher thread calls sane_cancel, the blocked read
    returns CANCELLED, and the scan ends long before the ≈ 0.8 s it takes whole."""
    cancel = threading.Event()
    timer = threading.Timer(0.25, cancel.set)
    timer.start()
    t0 = time.monotonic()
    with pytest.raises(ScanCancelledError, match="cancelled"):
        # the test device keeps options across opens in one process: undo an earlier injected error
        backend("python-sane").scan(ScanSettings("test:0", 100, 16, True, (0, 0, 50, 50),
                                                 extra={"read-delay": True, "read-delay-duration": 200000,
                                                        "read-return-value": "Default"}),
                                    LIGHT, cancel=cancel)
    timer.cancel()
    assert time.monotonic() - t0 < 0.6   # measured: 0.28 s (cancel at 0.25 s; the whole scan takes 0.82 s)


def test_settings_are_checked_against_the_device():
    b = backend()
    with pytest.raises(ScannerError, match="1..1200"):
        b.scan(ScanSettings("test:0", 2400, 16), LIGHT)
    with pytest.raises(ScannerError, match="lamp-off-scan"):
        b.scan(ScanSettings("test:0", 100, 16, lamp_off=True), LIGHT)
    with pytest.raises(ScannerError, match="outside 0..200 mm"):
        b.scan(ScanSettings("test:0", 100, 16, True, (0, 0, 250, 10)), LIGHT)
    with pytest.raises(ScannerError, match="no option --warp-drive"):
        b.scan(ScanSettings("test:0", 100, 16, extra={"warp-drive": 1}), LIGHT)
    with pytest.raises(ScannerError, match="no-such"):
        backend().capabilities("no-such:device")


def _plan(**extra):
    lights = tuple(Light(f"lamp sheet {r}°", (0.0, -0.70710678, 0.70710678), rotation=r) for r in (0, 90))
    return ScanPlan(lights, ScanSettings("test:0", 75, 16, True, (0, 0, 30, 30),
                                         extra={"test-picture": "Color pattern", **extra}), dark=False)


def test_session_with_the_test_scanner_cancel_and_resume(tmp_path):
    out = tmp_path / "s"
    cancel = threading.Event()
    with pytest.raises(ScanCancelledError):
        run_session(out, _plan(), backend(), progress=lambda p: p.step == 3 and cancel.set(), cancel=cancel)
    assert sorted(Journal(out).passes()) == [0, 1]
    resume_session(out)  # rebuilds the SANE backend from the journal
    s = load_session(out)
    assert (s.height, s.width, s.channels, s.dpi) == (88, 88, 3, 75.0)
    assert s.document["device"]["backend"] == "sane" and s.document["device"]["engine"] == "scanimage"


def test_session_error_leaves_it_resumable(tmp_path):
    out = tmp_path / "s"
    with pytest.raises(ScannerError, match="cover is open"):
        run_session(out, _plan(**{"read-return-value": "SANE_STATUS_COVER_OPEN"}), backend())
    state = session_state(out)
    assert state["done"] == [] and len(state["pending"]) == 5 and not state["complete"]
    assert Journal(out).records()[-1]["event"] == "error"


def test_plan_needing_lamp_off_is_refused_up_front(tmp_path):
    with pytest.raises(ScanPlanError, match="lamp-off-scan"):
        run_session(tmp_path / "s", ScanPlan((LIGHT,), ScanSettings("test:0", 75, 16)), backend())
    assert not (tmp_path / "s").exists()
