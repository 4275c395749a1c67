"""The lamp controller host (pyusb) against the reference firmware model, in-process.

pyusb's own ``usb.core.find``/``Device.ctrl_transfer`` run against ``FirmwareBackend``, an
``usb.backend.IBackend`` whose device is the firmware model, raising the errors libusb raises
for an unplugged (ENODEV), stalling (EPIPE) or silent (timeout) device.
"""

import errno
import struct
import threading
import time

import pytest
import usb.core

from glossscan_core.acquisition import plan_from_geometry, resume_session, run_session, session_state
from glossscan_core.acquisition.journal import Journal
from glossscan_core.acquisition.lamp_firmware import FirmwareBackend, FirmwareModel
from glossscan_core.acquisition.lamps import (INFO_FORMAT, REQ_SET_LEVELS, REQ_SET_WATCHDOG, RT_OUT,
                                              ControllerLights, LampController)
from glossscan_core.acquisition.simulated import SimulatedBackend
from glossscan_core.errors import LampControllerError
from glossscan_core.session import load_session


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def controller(channels=3, **kw):
    model = FirmwareModel(channels=channels, **kw)
    backend = FirmwareBackend(model)
    return LampController.open(backend=backend, timeout_ms=100), model, backend


def test_handshake_levels_and_sequence_read_back():
    c, model, _ = controller()
    assert c.info.protocol == (1, 0) and c.channels == 3 and c.info.level_bits == 16
    s = c.set_levels({1: 1.0, 2: 0.25})
    assert s.levels == (0, 65535, 16384) == tuple(model.levels) and s.sequence == 1 and not s.watchdog_tripped
    assert c.set_levels([0.5, 0, 0]).sequence == 2
    c._sequence = 0xFFFF
    assert c.off().sequence == 0  # the 16-bit sequence number wraps
    assert usb.core.find(backend=FirmwareBackend(model)).serial_number == "GLMP-0001"


def test_bad_levels_and_channels_are_refused_by_the_host():
    c, _, _ = controller()
    with pytest.raises(LampControllerError, match="channels 0..2"):
        c.set_levels({3: 1.0})
    with pytest.raises(LampControllerError, match=r"in \[0, 1\]"):
        c.set_levels([2.0, 0, 0])


def test_device_stalls_bad_headers():
    _, model, backend = controller()
    dev = usb.core.find(backend=backend)
    with pytest.raises(usb.core.USBError) as exc:  # SET_LEVELS claiming 4 channels on a 3-channel device
        dev.ctrl_transfer(RT_OUT, REQ_SET_LEVELS, 1, 0, b"\0" * 8)
    assert exc.value.errno == errno.EPIPE
    with pytest.raises(usb.core.USBError):  # the watchdog cannot be switched off
        dev.ctrl_transfer(RT_OUT, REQ_SET_WATCHDOG, 0, 0, b"")
    with pytest.raises(usb.core.USBError):  # unknown request
        dev.ctrl_transfer(RT_OUT, 0x7F, 0, 0, b"")
    assert model.sequence == 0 and model.watchdog_ms == 2000


def test_host_reports_a_stall_clearly():
    c, model, _ = controller()
    c.info = type(c.info)(c.info.protocol, 4, 16, 2000, 50, 60000, 0x100)  # host believes 4 channels
    with pytest.raises(LampControllerError, match="refused SET_LEVELS.*stall"):
        c.set_levels([1, 1, 1, 1])


def test_wrong_device_or_protocol_is_refused():
    class Future(FirmwareModel):
        def setup(self, rt, req, value, index, length, data=b""):
            raw = super().setup(rt, req, value, index, length, data)
            if req == 1:
                raw = struct.pack(INFO_FORMAT, b"GLMP", 2, 0, *struct.unpack(INFO_FORMAT, raw)[3:])
            return raw
    with pytest.raises(LampControllerError, match="protocol 2.0"):
        LampController.open(backend=FirmwareBackend(Future()))
    with pytest.raises(LampControllerError, match="no lamp controller 1209:6c67"):
        LampController.open(backend=FirmwareBackend())


def test_watchdog_switches_off_when_the_host_goes_silent():
    clock = FakeClock()
    c, model, _ = controller(watchdog_ms=500, clock=clock)
    c.set_levels([1, 1, 0])
    clock.t += 0.499
    assert c.state().levels == (65535, 65535, 0)  # a request re-arms the watchdog
    clock.t += 0.501
    model.tick()  # the MCU's timer interrupt
    assert model.levels == [0, 0, 0]
    s = c.state()
    assert s.watchdog_tripped and s.levels == (0, 0, 0) and s.ms_since_host == 501
    assert not c.set_levels([0, 1, 0]).watchdog_tripped  # SET_LEVELS clears the flag
    c.set_watchdog(100)
    assert c.info.watchdog_ms == 100 == model.watchdog_ms
    with pytest.raises(LampControllerError, match="50..60000"):
        c.set_watchdog(10)


def test_keepalive_keeps_the_lamps_on():
    """Real time: watchdog 400 ms, a PING every 50 ms for 1 s."""
    c, model, _ = controller(watchdog_ms=400)
    c.set_levels([1, 0, 0])
    with c.keepalive(0.05):
        time.sleep(1.0)
    assert not c.state().watchdog_tripped and model.levels == [65535, 0, 0]
    assert sum(1 for req, _ in model.log if req == 5) >= 5


def _lamp_plan():
    return plan_from_geometry("two-lamp", 300.0)  # lamp −45° on channel 0, reflector on channel 1


def test_session_switches_the_lamps_per_step(tmp_path):
    c, model, _ = controller(channels=2)
    applied = []
    real = model.setup

    def spy(rt, req, value, index, length, data=b""):
        out = real(rt, req, value, index, length, data)
        if req == REQ_SET_LEVELS:
            applied.append(tuple(model.levels))
        return out
    model.setup = spy
    run_session(tmp_path / "s", _lamp_plan(), SimulatedBackend(size_px=(16, 16)), ControllerLights(c))
    on, off = 65535, 0
    # 3 darks (all off), whites and sheets under lamp +45° (scanner lamp: all off), −45° (ch 0),
    # reflector (ch 1), the drift pass (scanner lamp), then every lamp off at the end.
    light = [(off, off), (on, off), (off, on)]
    assert applied == [(off, off)] * 3 + light + light + [(off, off), (off, off)]
    assert load_session(tmp_path / "s").passes[1].light.name == "lamp −45°"


@pytest.mark.parametrize("fault, message", [("unplug", "unplugged"), ("hang", "did not answer"),
                                            ("watchdog", "watchdog switched them off")])
def test_lamp_fault_mid_scan_leaves_the_session_intact(tmp_path, fault, message):
    """The controller is unplugged, hangs, or lets its watchdog trip during the 5th scan: a clear
    error, that pass is not kept, the four before it are, and the session resumes to the end."""
    clock = FakeClock()
    c, model, backend = controller(channels=2, clock=clock)
    out = tmp_path / "s"
    fired = threading.Event()

    def progress(p):
        if p.step == 5 and p.lines and not fired.is_set():
            fired.set()
            if fault == "watchdog":
                clock.t += 10.0  # the host went silent for 10 s
                model.tick()
            else:
                getattr(backend, fault)(model)
    with pytest.raises(LampControllerError, match=message):
        run_session(out, _lamp_plan(), SimulatedBackend(size_px=(32, 32)), ControllerLights(c), progress=progress)
    assert sorted(Journal(out).passes()) == [0, 1, 2, 3]
    assert not (out / _lamp_plan().steps()[4].file).exists() and not list(out.glob(".*.tmp"))
    rec = Journal(out).records()[-1]
    assert rec["event"] == "error" and rec["error"] == "LampControllerError"
    backend.replug(model)
    resume_session(out, lights=ControllerLights(LampController.open(backend=backend, timeout_ms=100)))
    assert session_state(out)["complete"] and len(load_session(out).passes) == 3
    assert model.levels == [0, 0]  # every lamp off at the end
