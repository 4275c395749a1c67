"""Runs INSIDE the QEMU guest (see vm.py): a dummy_hcd gadget served by the firmware model through
FunctionFS, and the pyusb/libusb host code talking to it over the guest kernel's USB stack.
Prints one line ``GLOSSSCAN-QEMU-RESULT {json}``."""
import json
import os
import sys
import threading
import time
import traceback

sys.path.insert(0, sys.argv[1])  # the repository

results = {}
G = "/sys/kernel/config/usb_gadget/glmp"
#: writable scratch space of the guest (vm.py mounts a tmpfs there; the host's /tmp stays visible)
SCRATCH = os.environ.get("GLOSSSCAN_GUEST_TMP", "/tmp")
FFS_MOUNT = os.path.join(SCRATCH, "ffs-lamp")


def write(path, text):
    with open(path, "w") as f:
        f.write(text)


def main():
    import usb.core
    from glossscan_core.acquisition.lamp_ffs import serve_functionfs
    from glossscan_core.acquisition.lamp_firmware import FirmwareModel
    from glossscan_core.acquisition.lamps import REQ_SET_LEVELS, RT_OUT, LampController
    from glossscan_core.errors import LampControllerError
    t0 = time.monotonic()
    os.makedirs(G + "/strings/0x409", exist_ok=True)
    write(G + "/idVendor", "0x1209")
    write(G + "/idProduct", "0x6c67")
    write(G + "/bcdUSB", "0x0200")
    write(G + "/strings/0x409/manufacturer", "GlossScan")
    write(G + "/strings/0x409/product", "Lamp controller (FunctionFS)")
    write(G + "/strings/0x409/serialnumber", "GLMP-QEMU")
    os.makedirs(G + "/configs/c.1", exist_ok=True)
    os.makedirs(G + "/functions/ffs.lamp", exist_ok=True)
    if not os.path.exists(G + "/configs/c.1/ffs.lamp"):
        os.symlink(G + "/functions/ffs.lamp", G + "/configs/c.1/ffs.lamp")
    os.makedirs(FFS_MOUNT, exist_ok=True)
    assert os.system(f"mount -t functionfs lamp {FFS_MOUNT}") == 0
    class Model(FirmwareModel):  # can be told to stop answering GET_STATE (a hung MCU)
        hang = 0.0

        def setup(self, rt, req, value, index, length, data=b""):
            if req == 3 and self.hang:
                time.sleep(self.hang)
            return super().setup(rt, req, value, index, length, data)
    model = Model(channels=3, watchdog_ms=2000)
    ready = threading.Event()
    server = threading.Thread(target=serve_functionfs, args=(FFS_MOUNT, model, ready), daemon=True)
    server.start()
    assert ready.wait(10)
    udc = sorted(os.listdir("/sys/class/udc"))[0]
    write(G + "/UDC", udc)
    deadline = time.monotonic() + 20
    while usb.core.find(idVendor=0x1209, idProduct=0x6C67) is None:
        assert time.monotonic() < deadline, "the gadget never enumerated"
        time.sleep(0.1)
    results["enumerated_s"] = round(time.monotonic() - t0, 2)
    c = LampController.open(timeout_ms=1000)  # pyusb's default backend: libusb 1.0
    results["backend"] = type(c.device._ctx.backend).__module__
    results["serial"] = c.device.serial_number
    results["info"] = [list(c.info.protocol), c.info.channels, c.info.watchdog_ms]
    s = c.set_levels({0: 1.0, 2: 0.5})
    results["levels"] = [s.sequence, list(s.levels), list(model.levels)]
    try:  # SET_LEVELS with 4 levels for 3 channels: refused on the header (wLength) -> STALL -> EPIPE
        c.device.ctrl_transfer(RT_OUT, REQ_SET_LEVELS, 9, 0, b"\0" * 8, 1000)
        results["stall"] = "no error"
    except usb.core.USBError as exc:
        results["stall"] = exc.errno
    results["after_stall"] = [c.state().sequence, list(model.levels)]
    c.set_watchdog(200)
    c.set_levels([1.0, 0, 0])
    time.sleep(0.6)
    st = c.state()
    results["watchdog"] = [st.watchdog_tripped, list(st.levels)]
    c.set_levels([1.0, 0, 0])
    with c.keepalive(0.04):
        time.sleep(0.8)
    st = c.state()
    results["keepalive"] = [st.watchdog_tripped, list(st.levels)]
    model.hang, c.timeout_ms = 1.5, 300
    try:
        c.state()
        results["timeout"] = "no error"
    except LampControllerError as exc:
        results["timeout"] = str(exc)
    model.hang, c.timeout_ms = 0.0, 1000
    time.sleep(2.0)
    try:
        results["after_timeout"] = list(c.set_levels([0, 1.0, 0]).levels)
    except LampControllerError as exc:
        results["after_timeout"] = str(exc)
    write(G + "/UDC", "\n")  # unplug
    time.sleep(0.5)
    try:
        c.state()
        results["unplug"] = "no error"
    except LampControllerError as exc:
        results["unplug"] = str(exc)
    results["total_s"] = round(time.monotonic() - t0, 2)
    session_phase(udc, model)
    results["total_s"] = round(time.monotonic() - t0, 2)


def plug(udc, model):
    """Serve FunctionFS again (an unbind closed ep0) and bind the gadget: the cable goes back in."""
    from glossscan_core.acquisition.lamp_ffs import serve_functionfs
    ready = threading.Event()
    threading.Thread(target=serve_functionfs, args=(FFS_MOUNT, model, ready), daemon=True).start()
    assert ready.wait(10)
    from glossscan_core.acquisition.lamps import LampController
    from glossscan_core.errors import LampControllerError
    write(G + "/UDC", udc)
    deadline = time.monotonic() + 20
    while True:  # until the kernel has enumerated it and it answers (as after a real replug)
        try:
            return LampController.open(timeout_ms=1000)
        except LampControllerError:
            assert time.monotonic() < deadline, "the gadget never enumerated again: " + repr(
                (sorted(os.listdir("/sys/bus/usb/devices")), open(G + "/UDC").read(),
                 os.popen("dmesg | tail -15").read()))
            time.sleep(0.2)


def session_phase(udc, model):
    """A session whose lamp controller is unplugged in the middle of its 5th scan, then resumed."""
    t0 = time.monotonic()
    from glossscan_core.acquisition import plan_from_geometry, resume_session, run_session, session_state
    from glossscan_core.acquisition.journal import Journal
    from glossscan_core.acquisition.lamps import ControllerLights
    from glossscan_core.acquisition.simulated import SimulatedBackend
    from glossscan_core.errors import LampControllerError
    from glossscan_core.session import load_session
    results["import_s"] = round(time.monotonic() - t0, 2)
    print("guest: session phase imported", results["import_s"], flush=True)
    c = plug(udc, model)
    c.set_watchdog(2000)
    out = os.path.join(SCRATCH, "session")

    def progress(p):
        if p.step == 5 and p.lines and os.path.exists(G + "/UDC") and open(G + "/UDC").read().strip():
            write(G + "/UDC", "\n")  # the cable is pulled mid-scan
    try:
        run_session(out, plan_from_geometry("two-lamp", 300.0), SimulatedBackend(size_px=(64, 64), seconds_per_pass=0.5),
                    ControllerLights(c), progress=progress)
        results["session_unplug"] = "no error"
    except LampControllerError as exc:
        results["session_unplug"] = str(exc)
    results["session_done_before"] = sorted(Journal(out).passes())
    print("guest: unplugged mid-session", results["session_unplug"][:60], flush=True)
    resume_session(out, lights=ControllerLights(plug(udc, model)))
    s = load_session(out)
    results["session_after"] = [session_state(out)["complete"], len(s.passes), list(model.levels)]
    results["session_s"] = round(time.monotonic() - t0, 2)


import faulthandler  # noqa: E402
faulthandler.dump_traceback_later(150, exit=True)  # a hang prints every thread's stack, then exits
try:
    main()
except Exception:
    results["exception"] = traceback.format_exc()
print("GLOSSSCAN-QEMU-RESULT " + json.dumps(results), flush=True)
