"""The lamp controller against a real Linux USB stack: a Debian kernel under QEMU (TCG) with
dummy_hcd + libcomposite + usb_f_fs; the firmware model serves FunctionFS (lamp_ffs.py) and the
host code talks to it through pyusb's libusb 1.0 backend (tests/acquisition/qemu/). One boot ≈ 65 s here
(measured 64 s: 17 s of it importing glossscan_core under TCG for the session part)."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "qemu"))
import vm  # noqa: E402

pytestmark = pytest.mark.slow   # qemu-system-x86 and busybox-static come from `make setup`


def test_lamp_controller_over_a_real_linux_usb_stack():
    result, log, seconds = vm.run(timeout_s=400)
    assert result is not None, "the guest printed no result; console:\n" + log[-3000:]
    assert "exception" not in result, result["exception"]
    assert result["backend"] == "usb.backend.libusb1" and result["serial"] == "GLMP-QEMU"
    assert result["info"] == [[1, 0], 3, 2000]
    assert result["levels"] == [1, [65535, 0, 32768], [65535, 0, 32768]]  # read back = applied
    assert result["stall"] == 32  # EPIPE: SET_LEVELS with the wrong wLength is stalled ...
    assert result["after_stall"] == [1, [65535, 0, 32768]]  # ... and changes nothing
    assert result["watchdog"] == [True, [0, 0, 0]]  # silent host: lamps off, flag set
    assert result["keepalive"] == [False, [65535, 0, 0]]
    assert "did not answer" in result["timeout"]
    assert result["after_timeout"] == [0, 65535, 0]  # a timeout leaves the controller usable
    assert "unplugged" in result["unplug"]
    # A session whose controller is unplugged during its 5th scan: a clear error, the four scans
    # before it kept; replugged, it resumes to a complete session with every lamp off at the end.
    assert "unplugged" in result["session_unplug"]
    assert result["session_done_before"] == [0, 1, 2, 3]
    assert result["session_after"] == [True, 3, [0, 0, 0]]
