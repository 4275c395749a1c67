"""Exceptions raised by glossscan_core, and the text of their messages.

Every error says what was wrong and what to do; the CLI prints the message
without a traceback, on one line, and exits with status 2. Names and values from
the user's files go into a message through :func:`printable`.
"""
import re

#: C0 and C1 control characters, DEL, and the Unicode line and paragraph separators
CONTROL_CHARACTERS = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def printable(text, limit: int | None = None) -> str:
    """``text`` (a path, a name, a library's message) fit for a one-line message: control characters
    (line breaks included) and lone surrogates escaped; beyond ``limit`` characters shortened in the middle."""
    s = str(text).encode("utf-8", "backslashreplace").decode("utf-8")
    s = CONTROL_CHARACTERS.sub(lambda m: ascii(m.group())[1:-1], s)
    return s if limit is None or len(s) <= limit else f"{s[:limit * 2 // 5]}…{s[-(limit // 2):]}"


def one_line(message) -> str:
    """``message`` as one line: its lines joined by "; ", the rest :func:`printable`."""
    parts = [part.strip() for part in str(message).splitlines()]
    return printable("; ".join(part for part in parts if part) or "(no message)")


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
    """The output exists (pass --force to replace it), or it is, holds or lies inside an input."""


class OutputError(GlossScanError):
    """An output cannot be written there: below a file, too long, a mount point, a read-only or
    full file system, no permission, or a write that failed."""


class BusyError(GlossScanError):
    """Another GlossScan process holds the lock of the output folder or session being written."""


class UnsolvableSessionError(GlossScanError):
    """The passes of a session cannot give a map set: clipped, black or unusable values, or too
    few pixels solved."""


class MapSetError(GlossScanError):
    """A map set folder is missing, incomplete, or holds unreadable or mismatched maps."""


# --- acquisition (glossscan_core.acquisition) ---------------------------------------------
class AcquisitionError(GlossScanError):
    """Scanning, lamp switching or importing scans failed; the session stays resumable."""


class ScanPlanError(AcquisitionError):
    """A scan plan is malformed, or does not match the session being resumed."""


class ScanCancelledError(AcquisitionError):
    """The user cancelled a scan; finished passes are kept and the session can be resumed."""


class ScannerError(AcquisitionError):
    """The scanner (SANE backend or scanimage) reported an error or stopped answering."""


class JournalError(AcquisitionError):
    """A session journal is unreadable, or a recorded pass no longer matches its checksum."""


class FolderImportError(AcquisitionError):
    """Scans to import disagree in size, dpi or bit depth, or do not match the description."""


class LampControllerError(AcquisitionError):
    """The USB lamp controller is missing, unplugged, stalled, timed out or answered wrongly."""


class RegistrationError(GlossScanError):
    """Passes of a rotate-and-rescan session cannot be registered to each other."""


# --- colour and spectra (glossscan_core.colorimetry) -----------------------------------------
class ColourError(GlossScanError):
    """A colour characterisation, spectral estimation or illuminant request cannot be done."""


class IlluminantError(ColourError):
    """An illuminant name is unknown, or an SPD file is missing or malformed."""


class SpectralError(ColourError):
    """Multi-band data or spectral files are missing, inconsistent or malformed."""


class ChartError(ColourError):
    """A colour chart cannot be located or measured in a scan (corners, size, clipping)."""


class ColourCorrectionError(ColourError):
    """A colour-correction file is missing, malformed or of an unknown kind."""


class SFSInputError(GlossScanError):
    """Shape from shading got an unusable image, albedo, light or weights."""


class TwoLampError(GlossScanError):
    """The lamps or inputs cannot be used for two-lamp photometric stereo."""


class AlbedoVariesError(GlossScanError):
    """The albedo varies from pixel to pixel: the two-lamp problem is ill-posed with the albedo given."""


class SimulatorError(GlossScanError):
    """A simulated scan cannot be made as asked (unknown sheet kind, geometry, variant or option)."""
