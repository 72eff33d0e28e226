"""Domain errors shared by the whole platform.

Every error carries a message a person can act on: what was wrong, where (file, key, line) and what
to do.  Low-level exceptions (``KeyError``, ``OSError``, ``struct.error``) are re-raised as one of these.
"""

from __future__ import annotations


class StudyError(Exception):
    """Base class of every error the platform raises on purpose; the CLI prints its message."""


class ProtocolError(StudyError, ValueError):
    """A protocol file is missing, malformed or inconsistent."""


class DataFormatError(StudyError, ValueError):
    """A data file does not follow the documented data layout (``docs/data-format.md``)."""


class DeviceError(StudyError):
    """A device (tracker, robot, headset stream) could not be reached or stopped answering."""
