"""Serve the lamp controller's firmware model as a real USB device through Linux FunctionFS.

On a Linux machine with a USB device controller (or ``dummy_hcd``, which loops a gadget back
to the same machine's USB host stack), a configfs gadget with one FunctionFS function
``ffs.<name>`` mounted at ``mountpoint`` becomes the lamp controller: this module writes the
function's descriptors to ``ep0`` and answers its control requests with
:class:`~glossscan_core.acquisition.lamp_firmware.FirmwareModel`. pyusb's libusb backend on
the host side then talks to it exactly as to the hardware. A timer thread runs the model's
watchdog (the MCU's timer interrupt).

FunctionFS acknowledges OUT data as soon as it is read, so an OUT request is refused (STALL)
from its setup packet alone (``FirmwareModel.check_header``), before its data are read.
"""

from __future__ import annotations

import os
import struct
import threading

from .lamp_firmware import FirmwareModel, Stall

__all__ = ["serve_functionfs", "ffs_descriptors", "ffs_strings"]

FUNCTIONFS_DESCRIPTORS_MAGIC_V2, FUNCTIONFS_STRINGS_MAGIC = 3, 2
FUNCTIONFS_HAS_FS_DESC, FUNCTIONFS_HAS_HS_DESC = 1, 2
EVENT_SIZE = 12  # struct usb_functionfs_event: usb_ctrlrequest (8) + type (1) + pad (3)
BIND, UNBIND, ENABLE, DISABLE, SETUP, SUSPEND, RESUME = range(7)


def ffs_descriptors() -> bytes:
    """Descriptors v2: full and high speed, one vendor-class interface with no endpoints (EP0 only)."""
    interface = struct.pack("<BBBBBBBBB", 9, 4, 0, 0, 0, 0xFF, 0, 0, 0)
    body = struct.pack("<II", 1, 1) + interface + interface
    head = struct.pack("<III", FUNCTIONFS_DESCRIPTORS_MAGIC_V2, 12 + len(body),
                       FUNCTIONFS_HAS_FS_DESC | FUNCTIONFS_HAS_HS_DESC)
    return head + body


def ffs_strings() -> bytes:
    """No strings of the function's own (the gadget's configfs strings name the device)."""
    return struct.pack("<IIII", FUNCTIONFS_STRINGS_MAGIC, 16, 0, 0)


def serve_functionfs(mountpoint, model: FirmwareModel | None = None, ready: threading.Event | None = None,
                     stop: threading.Event | None = None, tick_s: float = 0.01) -> FirmwareModel:
    """Write the descriptors to ``mountpoint/ep0`` and answer requests until UNBIND or ``stop``.

    ``ready`` is set once the descriptors are written (the gadget may then be bound to a UDC).
    Returns the model (its state after the gadget went away). Unbinding the gadget (an unplug)
    ends the function: ep0 is closed, which FunctionFS requires before the gadget can be bound
    again; to replug, call this again (new descriptors), then bind the UDC.
    """
    model = model or FirmwareModel()
    stop = stop or threading.Event()
    fd = os.open(os.path.join(str(mountpoint), "ep0"), os.O_RDWR)
    os.write(fd, ffs_descriptors())
    os.write(fd, ffs_strings())
    if ready is not None:
        ready.set()

    def watchdog():
        while not stop.wait(tick_s):
            with model.lock:
                model.tick()
    timer = threading.Thread(target=watchdog, name="lamp-watchdog", daemon=True)
    timer.start()
    try:
        while not stop.is_set():
            events = os.read(fd, EVENT_SIZE * 4)
            for k in range(0, len(events) - EVENT_SIZE + 1, EVENT_SIZE):
                rt, req, value, index, length, kind = struct.unpack_from("<BBHHHB", events, k)
                if kind == UNBIND:
                    stop.set()
                elif kind == SETUP:
                    _setup(fd, model, rt, req, value, index, length)
    finally:
        stop.set()
        timer.join()
        os.close(fd)
    return model


def _setup(fd, model, rt, req, value, index, length):
    try:
        if rt & 0x80:  # IN: answer with data, or stall by reading (the wrong direction)
            try:
                answer = model.setup(rt, req, value, index, length)
            except Stall:
                _stall(lambda: os.read(fd, 0))
                return
            os.write(fd, answer[:length])
        else:  # OUT: refuse on the header alone, else read (and so acknowledge) the data
            try:
                with model.lock:
                    model.check_header(rt, req, value, index, length)
            except Stall:
                _stall(lambda: os.write(fd, b""))
                return
            data = os.read(fd, length) if length else (os.read(fd, 0) or b"")
            try:
                model.setup(rt, req, value, index, length, data)
            except Stall:
                pass  # the data were acknowledged already: nothing left to refuse
    except OSError:
        pass  # the host went away mid-request (unplug, reset): the next event says so


def _stall(action):
    try:
        action()
    except OSError:
        pass  # EL2HLT: the stall was sent
