"""Boot a Debian kernel under QEMU (software emulation, ``-accel tcg``: KVM hangs here) whose
initramfs loads dummy_hcd + libcomposite + usb_f_fs and 9p, mounts this machine's root file
system read-only over virtio-9p, and runs ``guest_lamps.py`` from the repository with the
project's own Python: the firmware model serves FunctionFS, pyusb's libusb backend talks to it.

    python tests/acquisition/qemu/vm.py            # prints the guest's JSON result

Needs qemu-system-x86, busybox-static and udev (``make setup``) and a Debian kernel package, fetched
with ``apt-get download`` into ``$GLOSSSCAN_QEMU_CACHE`` (default ~/.cache/glossscan-qemu).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
CACHE = Path(os.environ.get("GLOSSSCAN_QEMU_CACHE", Path.home() / ".cache" / "glossscan-qemu"))
MODULES = ["virtio_pci", "9pnet_virtio", "9p", "configfs", "dummy_hcd", "libcomposite", "usb_f_fs"]
MARK = "GLOSSSCAN-QEMU-RESULT "


def kernel() -> tuple[Path, Path]:
    """(vmlinuz, modules dir) of a Debian amd64 kernel, downloaded once into CACHE."""
    CACHE.mkdir(parents=True, exist_ok=True)
    found = sorted(CACHE.glob("root/boot/vmlinuz-*"))
    if not found:
        deps = subprocess.run(["apt-cache", "depends", "linux-image-amd64"], capture_output=True, text=True).stdout
        if "Depends" not in deps:
            subprocess.run(["apt-get", "update", "-qq"], check=True)
            deps = subprocess.run(["apt-cache", "depends", "linux-image-amd64"], capture_output=True, text=True).stdout
        package = re.search(r"Depends: (linux-image-\S+)", deps).group(1)
        subprocess.run(["apt-get", "download", "-qq", package], cwd=CACHE, check=True)
        deb = next(CACHE.glob(f"{package}_*.deb"))
        subprocess.run(["dpkg-deb", "-x", str(deb), str(CACHE / "root")], check=True)
        deb.unlink()
        found = sorted(CACHE.glob("root/boot/vmlinuz-*"))
    vmlinuz = found[-1]
    return vmlinuz, CACHE / "root" / "lib" / "modules" / vmlinuz.name[len("vmlinuz-"):]


def module_order(moddir: Path, wanted) -> list[Path]:
    """The .ko files of ``wanted`` and their dependencies (from each module's .modinfo), in load order."""
    files = {p.name.split(".ko")[0].replace("-", "_"): p for p in moddir.rglob("*.ko*")}
    order: list[Path] = []

    def visit(name):
        name = name.replace("-", "_")
        path = files[name]
        if path in order:
            return
        m = re.search(rb"depends=([\w,-]*)\0", path.read_bytes())
        for dep in filter(None, (m.group(1).decode().split(",") if m else [])):
            visit(dep)
        order.append(path)
    for w in wanted:
        visit(w)
    return order


def _cpio(entries) -> bytes:
    """A newc cpio archive of (name, mode, data) entries."""
    out = bytearray()
    for ino, (name, mode, data) in enumerate(list(entries) + [("TRAILER!!!", 0, b"")], 1):
        nb = name.encode() + b"\0"
        head = "070701" + "".join(f"{v:08x}" for v in (ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(nb), 0))
        out += head.encode() + nb
        out += b"\0" * (-len(out) % 4) + data
        out += b"\0" * (-len(out) % 4)
    return bytes(out)


INIT = """#!/bin/busybox sh
/bin/busybox --install -s /bin
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t devtmpfs dev /dev
for m in $(cat /modules.order); do insmod /lib/modules/$m || echo "insmod $m failed"; done
mkdir -p /host
mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=262144 hostroot /host || echo "9p mount failed"
mount --bind /proc /host/proc; mount --bind /sys /host/sys; mount --bind /dev /host/dev
mount -t configfs none /host/sys/kernel/config
mount -t tmpfs run /host/run
# the guest's scratch space: not a tmpfs over /tmp, which would hide a checkout or venv kept there
mkdir -p /host/run/glossscan
export TMPDIR=/run/glossscan GLOSSSCAN_GUEST_TMP=/run/glossscan
# udevd re-announces kernel uevents; libusb (built with udev) learns of plugs and unplugs from it
chroot /host /lib/systemd/systemd-udevd --daemon --resolve-names=never 2>/dev/null || echo "no udevd"
REPO=$(sed -n 's/.*glossscan.repo=\\([^ ]*\\).*/\\1/p' /proc/cmdline)
PY=$(sed -n 's/.*glossscan.python=\\([^ ]*\\).*/\\1/p' /proc/cmdline)
chroot /host $PY $REPO/tests/acquisition/qemu/guest_lamps.py $REPO
poweroff -f
"""


def initramfs(moddir: Path) -> Path:
    busybox = shutil.which("busybox")
    if busybox is None:
        raise RuntimeError("busybox is not installed (apt-get install busybox-static; `make setup` does it)")
    mods = module_order(moddir, MODULES)
    entries = [(d, 0o40755, b"") for d in ("bin", "proc", "sys", "dev", "lib", "lib/modules", "host", "tmp")]
    entries += [("bin/busybox", 0o100755, Path(busybox).read_bytes()), ("init", 0o100755, INIT.encode()),
                ("modules.order", 0o100644, "\n".join(p.name for p in mods).encode() + b"\n")]
    entries += [(f"lib/modules/{p.name}", 0o100644, p.read_bytes()) for p in mods]
    path = CACHE / "initramfs.cpio"
    path.write_bytes(_cpio(entries))
    return path


def run(timeout_s: float = 300.0) -> tuple[dict | None, str, float]:
    """Boot the VM; returns (the guest's result or None, the console log, seconds)."""
    import time
    vmlinuz, moddir = kernel()
    initrd = initramfs(moddir)
    python = Path(sys.executable)
    python = REPO / ".venv" / "bin" / "python" if (REPO / ".venv" / "bin" / "python").exists() else python
    cmd = ["qemu-system-x86_64", "-accel", "tcg", "-m", "1024", "-smp", "1", "-nographic", "-no-reboot",
           "-kernel", str(vmlinuz), "-initrd", str(initrd),
           "-append", f"console=ttyS0 quiet loglevel=3 panic=-1 glossscan.repo={REPO} glossscan.python={python}",
           "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap"]
    t0 = time.monotonic()
    try:
        res = subprocess.run(cmd, capture_output=True, timeout=timeout_s, stdin=subprocess.DEVNULL)
        log = (res.stdout + res.stderr).decode("utf-8", "replace")
    except subprocess.TimeoutExpired as exc:  # keep what the guest said before it hung
        log = ((exc.stdout or b"") + (exc.stderr or b"")).decode("utf-8", "replace") + \
            f"\n[vm.py: killed after {timeout_s:g} s]"
    seconds = time.monotonic() - t0
    found = re.search(re.escape(MARK) + r"(\{.*\})", log)  # the console may prefix escape codes
    return (None if found is None else json.loads(found.group(1))), log, seconds


if __name__ == "__main__":
    result, log, seconds = run()
    print(log[-3000:] if result is None else json.dumps(result, indent=2))
    print(f"VM run: {seconds:.1f} s")
