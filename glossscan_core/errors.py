"""Exceptions raised by glossscan_core.

Every error says what was wrong and what to do; the CLI prints the message
without a traceback and exits with status 2.
"""


class GlossScanError(Exception):
    """Base class of every error that glossscan_core raises on purpose."""


class SessionError(GlossScanError):
    """A session folder or its session.json is malformed or incomplete."""


class ImageError(GlossScanError):
    """An image file is missing, unreadable, of an unsupported kind, or holds bad values."""


class ImageMismatchError(SessionError):
    """Images of one session differ in size or channel count."""


class LightDirectionError(SessionError):
    """A light direction is not a finite unit vector pointing above the sheet."""


class TooFewPassesError(GlossScanError):
    """The chosen method needs more (or other) passes than the session holds."""


class CoplanarLightsError(GlossScanError):
    """All light directions lie in one plane: photometric stereo cannot see one normal component."""


class OutputExistsError(GlossScanError):
    """The output folder exists and is not empty; pass --force to replace it."""
