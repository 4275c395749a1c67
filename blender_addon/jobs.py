"""Reconstruct off the UI thread: a worker thread with progress and cooperative cancel.

``glossscan_core.reconstruct.reconstruct`` reports each stage through its ``progress`` callback;
the job records the message and the fraction done, and raises out of the callback when the
user cancelled, so the pipeline stops before it moves its temporary output into place (it
never leaves a partial map set). Pure Python: no bpy, usable from the modal operator, or
synchronously in ``bpy.app.background`` where timers never fire (docs/conventions.md, Blender facts).
"""
import threading
import traceback

#: progress messages of glossscan_core.reconstruct (their first word) and the fraction done after each.
STAGES = {"method": 0.05, "normals": 0.4, "joint": 0.75, "wrote": 1.0}


class Cancelled(Exception):
    """Raised from the progress callback once the user cancelled."""


class ReconstructJob:
    """One reconstruct run: ``start()`` in a thread or ``run()`` synchronously, ``cancel()`` any time."""

    def __init__(self, session_dir, out_dir, method="auto", force=False):
        self.session_dir, self.out_dir, self.method, self.force = session_dir, out_dir, method, force
        self.fraction = 0.0
        self.message = ""
        self.report = None
        self.error = None
        self.trace = ""
        self.cancelled = False
        self.done = threading.Event()
        self._cancel = threading.Event()
        self._thread = None

    def _progress(self, message):
        self.message = message
        self.fraction = max(self.fraction, STAGES.get(message.split(" ", 1)[0], self.fraction))
        if self._cancel.is_set() and not message.startswith("wrote"):
            raise Cancelled()

    def run(self):
        try:
            from glossscan_core.reconstruct import reconstruct
            self._progress("starting")
            self.report = reconstruct(self.session_dir, self.out_dir, method=self.method, force=self.force,
                                      progress=self._progress)
        except Cancelled:
            self.cancelled = True
        except Exception as exc:  # handed to the operator, which reports it to the user
            self.error = exc
            self.trace = traceback.format_exc()
        finally:
            self.done.set()
        return self

    def start(self):
        self._thread = threading.Thread(target=self.run, daemon=True, name="glossscan-reconstruct")
        self._thread.start()
        return self

    def cancel(self):
        self._cancel.set()


class ScanJob:
    """A scan by a thread-safe backend (backends.THREAD_SAFE) in a worker thread.

    Prompts (place the sheet, switch a lamp) block the worker until :meth:`answer` (the panel's
    Continue button) or :meth:`cancel`; the message waits in :attr:`question`.
    """

    def __init__(self, scan, **kwargs):
        self._scan, self._kwargs = scan, kwargs
        self.fraction, self.message, self.question = 0.0, "", ""
        self.result = self.error = None
        self.trace = ""
        self.cancelled = False
        self.done = threading.Event()
        self._cancel = threading.Event()
        self._answer = threading.Event()

    def _progress(self, message, fraction=None):
        self.message = message
        if fraction is not None:
            self.fraction = fraction

    def prompt(self, message):
        from glossscan_core.errors import ScanCancelledError
        self.question = message
        self._answer.clear()
        while not self._answer.wait(0.1):
            if self._cancel.is_set():
                self.question = ""
                raise ScanCancelledError("cancelled while waiting; finished passes are kept in the session")
        self.question = ""

    def answer(self):
        self._answer.set()

    def run(self, interactive=True):
        try:
            self.result = self._scan(**self._kwargs, prompt=self.prompt if interactive else None,
                                     progress=self._progress, cancel=self._cancel)
            self.fraction = 1.0
        except Exception as exc:  # handed to the operator, which reports it
            from glossscan_core.errors import ScanCancelledError
            self.cancelled = isinstance(exc, ScanCancelledError)
            self.error = None if self.cancelled else exc
            self.trace = traceback.format_exc()
        finally:
            self.done.set()
        return self

    def start(self):
        threading.Thread(target=self.run, daemon=True, name="glossscan-scan").start()
        return self

    def cancel(self):
        self._cancel.set()
