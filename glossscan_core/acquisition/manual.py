"""Manual lamps and sheet turns: the user is asked, between passes, to switch a lamp or turn the sheet.

:class:`ManualLights` asks through a ``prompt(message)`` callable: :func:`cli_prompt` in a
terminal, a dialog in the Blender Scan panel (the add-on passes its own callable, which raises
:class:`~glossscan_core.errors.ScanCancelledError` when the user cancels). The session runner
itself asks for the placement of the white reference and the sheet (including its rotation).
"""

from __future__ import annotations

import sys

from ..errors import ScanCancelledError
from .base import Light
from .plan import Step
from .runner import Lights

__all__ = ["ManualLights", "cli_prompt"]


def cli_prompt(message: str, stream_in=None, stream_out=None) -> None:
    """Print ``message`` and wait for Enter; 'q' or end of input cancels (ScanCancelledError)."""
    stream_in = stream_in or sys.stdin
    stream_out = stream_out or sys.stderr
    print(f"\n>>> {message}\n    Press Enter when ready (q + Enter cancels; the session stays resumable).",
          file=stream_out, flush=True)
    answer = stream_in.readline()
    if not answer or answer.strip().lower() in ("q", "quit", "cancel"):
        raise ScanCancelledError("cancelled at the prompt; finished passes are kept, run "
                                 "`glossscan scan resume FOLDER` to go on")


class ManualLights(Lights):
    """Lamps switched by hand: asks once whenever the lamp set of the next pass differs."""

    kind = "manual"

    def __init__(self, prompt=cli_prompt):
        self.prompt, self._current = prompt, object()

    def set(self, light: Light | None, step: Step) -> None:
        want = None if light is None else (light.scanner_lamp, light.name)
        if want == self._current:
            return
        if light is None:
            self.prompt("Switch every external lamp OFF (dark frame; the scanner lamp is switched off too).")
        elif light.scanner_lamp:
            self.prompt(f"Switch every external lamp OFF: the scanner's own lamp lights '{light.name}'.")
        else:
            self.prompt(f"Switch ON only the lamp '{light.name}' (every other external lamp off).")
        self._current = want

    def off(self) -> None:
        self._current = object()
