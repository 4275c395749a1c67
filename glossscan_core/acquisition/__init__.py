"""Acquisition: every source of scans behind one interface, and sessions that never lose a pass.

Backends (:class:`Backend`: devices, capabilities, scan → 16-bit image + dpi + metadata):

- ``simulated`` (default): a synthetic sheet of the forward model, or of any renderer passed in;
- ``sane``: any SANE scanner, through python-sane's ``arr_scan()`` or the ``scanimage`` program;
- ``folder``: scans made with any software, imported one file per pass (:mod:`.folder`).

Lights: the scanner's own lamp, a USB lamp controller (:mod:`.lamps`) or manual lamps and
sheet turns (:mod:`.manual`). The session runner (:mod:`.runner`) carries out a
:class:`ScanPlan` (:mod:`.plan`) with an append-only journal and resumes after any crash.
"""

from .backends import BACKENDS, make_backend
from .base import Backend, Capabilities, DeviceInfo, Light, ScanResult, ScanSettings
from .plan import ScanPlan, Step, load_plan, plan_from_geometry
from .runner import Lights, SessionProgress, resume_session, run_session, session_state

__all__ = ["Backend", "Capabilities", "DeviceInfo", "Light", "ScanResult", "ScanSettings", "ScanPlan", "Step",
           "load_plan", "plan_from_geometry", "Lights", "SessionProgress", "run_session", "resume_session",
           "session_state", "make_backend", "BACKENDS"]
