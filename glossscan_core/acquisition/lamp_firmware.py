"""Reference firmware model of the lamp controller (protocol v1.0, :mod:`.lamps`), and a pyusb
backend through which the host code talks to it in-process.

:class:`FirmwareModel` is the device side as an MCU would run it: USB descriptors, the setup
request handler (header checks → STALL, SET_LEVELS with its sequence number, GET_STATE) and the
watchdog that switches the lamps off when the host goes silent. Port it to C line by line; the
same object can serve a Linux FunctionFS gadget (ep0 events).

:class:`FirmwareBackend` implements pyusb's ``usb.backend.IBackend`` over one or more models, so
``usb.core.find(backend=...)`` and ``Device.ctrl_transfer`` run pyusb's real code paths, with the
errors libusb gives for a device that is unplugged (ENODEV), STALLs (EPIPE) or does not answer
(timeout). ``unplug()``, ``hang()`` and ``replug()`` put a model in those states.
"""

from __future__ import annotations

import errno
import struct
import threading
import time
from dataclasses import dataclass

import usb.backend
import usb.core

from .lamps import (FLAG_WATCHDOG_TRIPPED, INFO_FORMAT, MAGIC, PRODUCT_ID, PROTOCOL_VERSION, REQ_GET_INFO,
                    REQ_GET_STATE, REQ_PING, REQ_SET_LEVELS, REQ_SET_WATCHDOG, RT_IN, RT_OUT, STATE_FORMAT,
                    VENDOR_ID)

__all__ = ["FirmwareModel", "FirmwareBackend", "Stall", "device_descriptor_bytes", "FIRMWARE_VERSION"]

FIRMWARE_VERSION = 0x0100


class Stall(Exception):
    """The device answers the request with a STALL handshake."""


def device_descriptor_bytes(vid=VENDOR_ID, pid=PRODUCT_ID) -> bytes:
    """The 18-byte USB device descriptor: vendor class, EP0 64 bytes, one configuration."""
    return struct.pack("<BBHBBBBHHHBBBB", 18, 1, 0x0200, 0xFF, 0, 0, 64, vid, pid, FIRMWARE_VERSION, 1, 2, 3, 1)


class FirmwareModel:
    """The controller's firmware: ``channels`` lamp outputs (16-bit PWM levels) and a watchdog.

    clock : seconds, monotonic (an MCU's tick counter); the watchdog is evaluated on every
        request and by :meth:`tick` (the MCU's timer interrupt).
    """

    def __init__(self, channels: int = 4, watchdog_ms: int = 2000, watchdog_min_ms: int = 50,
                 watchdog_max_ms: int = 60000, clock=time.monotonic, serial: str = "GLMP-0001"):
        self.channels, self.serial = channels, serial
        self.watchdog_ms, self.watchdog_min_ms, self.watchdog_max_ms = watchdog_ms, watchdog_min_ms, watchdog_max_ms
        self.clock = clock
        self.levels = [0] * channels
        self.sequence = 0
        self.flags = 0
        self.last_host = clock()
        self.lock = threading.Lock()
        self.log: list[tuple[int, int]] = []  # (bRequest, wValue) of each accepted request

    # ------------------------------------------------------------ the watchdog (timer interrupt)
    def tick(self) -> None:
        now = self.clock()
        if (now - self.last_host) * 1000.0 >= self.watchdog_ms and any(self.levels):
            self.levels = [0] * self.channels
            self.flags |= FLAG_WATCHDOG_TRIPPED

    # ------------------------------------------------------------ ep0 setup handler
    def check_header(self, bmRequestType: int, bRequest: int, wValue: int, wIndex: int, wLength: int) -> None:
        """Raise Stall unless the setup packet alone is acceptable (all FunctionFS lets an OUT
        request be refused on, docs/conventions.md, Blender facts)."""
        if wIndex != 0:
            raise Stall("no such interface")
        n = self.channels
        table = {REQ_GET_INFO: (RT_IN, struct.calcsize(INFO_FORMAT)),
                 REQ_GET_STATE: (RT_IN, struct.calcsize(STATE_FORMAT) + 2 * n),
                 REQ_SET_LEVELS: (RT_OUT, 2 * n), REQ_SET_WATCHDOG: (RT_OUT, 0), REQ_PING: (RT_OUT, 0)}
        if bRequest not in table or table[bRequest] != (bmRequestType, wLength):
            raise Stall("request header not accepted")
        if bRequest == REQ_SET_WATCHDOG and not self.watchdog_min_ms <= wValue <= self.watchdog_max_ms:
            raise Stall("watchdog out of range")

    def setup(self, bmRequestType: int, bRequest: int, wValue: int, wIndex: int, wLength: int,
              data: bytes = b"") -> bytes:
        """Handle one control request; returns the IN data (b"" for OUT). Raises Stall."""
        with self.lock:
            self.tick()  # expire before the host's request counts as a sign of life
            self.check_header(bmRequestType, bRequest, wValue, wIndex, wLength)
            n = self.channels
            now = self.clock()
            since = min(65535, int((now - self.last_host) * 1000.0))
            self.last_host = now
            self.log.append((bRequest, wValue))
            if bRequest == REQ_GET_INFO:
                return struct.pack(INFO_FORMAT, MAGIC, *PROTOCOL_VERSION, n, 16, self.watchdog_ms,
                                   self.watchdog_min_ms, self.watchdog_max_ms, FIRMWARE_VERSION)
            if bRequest == REQ_GET_STATE:
                return struct.pack(STATE_FORMAT, self.sequence, self.flags, n, self.watchdog_ms, since) + \
                    struct.pack(f"<{n}H", *self.levels)
            if bRequest == REQ_SET_LEVELS:
                self.levels = list(struct.unpack(f"<{n}H", bytes(data)))
                self.sequence = wValue
                self.flags &= ~FLAG_WATCHDOG_TRIPPED
            elif bRequest == REQ_SET_WATCHDOG:
                self.watchdog_ms = wValue
            return b""


# ---------------------------------------------------------------------------- pyusb backend
@dataclass
class _Descriptor:
    """Attributes pyusb's Device reads from a backend's device descriptor."""

    bLength: int
    bDescriptorType: int
    bcdUSB: int
    bDeviceClass: int
    bDeviceSubClass: int
    bDeviceProtocol: int
    bMaxPacketSize0: int
    idVendor: int
    idProduct: int
    bcdDevice: int
    iManufacturer: int
    iProduct: int
    iSerialNumber: int
    bNumConfigurations: int
    address: int = 1
    bus: int = 1
    port_number: int = 1
    port_numbers: tuple = (1,)
    speed: int = 2  # full speed


@dataclass
class _Config:
    bLength: int = 9
    bDescriptorType: int = 2
    wTotalLength: int = 18
    bNumInterfaces: int = 1
    bConfigurationValue: int = 1
    iConfiguration: int = 0
    bmAttributes: int = 0x80
    bMaxPower: int = 50
    extra_descriptors: bytes = b""


@dataclass
class _Interface:
    bLength: int = 9
    bDescriptorType: int = 4
    bInterfaceNumber: int = 0
    bAlternateSetting: int = 0
    bNumEndpoints: int = 0
    bInterfaceClass: int = 0xFF
    bInterfaceSubClass: int = 0
    bInterfaceProtocol: int = 0
    iInterface: int = 0
    extra_descriptors: bytes = b""


class _Slot:
    def __init__(self, model, address):
        self.model, self.address = model, address
        self.state = "attached"  # attached | unplugged | hung


class FirmwareBackend(usb.backend.IBackend):
    """pyusb ``IBackend`` serving :class:`FirmwareModel` devices (see the module docstring)."""

    def __init__(self, *models):
        self.slots = [_Slot(m, i + 1) for i, m in enumerate(models)]
        self.strings = {}

    # fault injection ---------------------------------------------------------------
    def _slot(self, model) -> _Slot:
        return next(s for s in self.slots if s.model is model)

    def unplug(self, model) -> None:
        self._slot(model).state = "unplugged"

    def hang(self, model) -> None:
        self._slot(model).state = "hung"

    def replug(self, model) -> None:
        self._slot(model).state = "attached"

    # IBackend --------------------------------------------------------------------
    def enumerate_devices(self):
        return [s for s in self.slots if s.state != "unplugged"]

    def get_device_descriptor(self, dev):
        fields = struct.unpack("<BBHBBBBHHHBBBB", device_descriptor_bytes())
        return _Descriptor(*fields, address=dev.address)

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError(config)
        return _Config()

    def get_interface_descriptor(self, dev, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError(intf)
        return _Interface()

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        raise IndexError(ep)

    def open_device(self, dev):
        self._alive(dev, 0)
        return dev

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        self._alive(dev_handle, 0)

    def get_configuration(self, dev_handle):
        self._alive(dev_handle, 0)
        return 1

    def claim_interface(self, dev_handle, intf):
        self._alive(dev_handle, 0)

    def release_interface(self, dev_handle, intf):
        pass

    def _alive(self, slot, timeout_ms):
        if slot.state == "unplugged":
            # libusb: LIBUSB_ERROR_NO_DEVICE (-4) -> errno ENODEV
            raise usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)
        if slot.state == "hung":
            time.sleep(timeout_ms / 1000.0)
            raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        self._alive(dev_handle, timeout)
        length = len(data) * data.itemsize
        out = not bmRequestType & 0x80
        if bmRequestType == 0x80 and bRequest == 6 and wValue >> 8 == 3:  # GET_DESCRIPTOR(string)
            index = wValue & 0xFF
            text = {0: None, 1: "GlossScan", 2: "Lamp controller", 3: dev_handle.model.serial}[index]
            raw = b"\x04\x03\x09\x04" if text is None else bytes([2 + 2 * len(text), 3]) + text.encode("utf-16-le")
            raw = raw[:length]
            data[:len(raw)] = type(data)(data.typecode, raw)
            return len(raw)
        try:
            answer = dev_handle.model.setup(bmRequestType, bRequest, wValue, wIndex, length,
                                            data.tobytes() if out else b"")
        except Stall:
            # libusb: LIBUSB_ERROR_PIPE (-9) -> errno EPIPE
            raise usb.core.USBError("Pipe error", -9, errno.EPIPE) from None
        if out:
            return length
        n = min(len(answer), length)
        data[:n] = type(data)(data.typecode, answer[:n])
        return n
