"""Errors of the FRI 1.x client and virtual KRC.

Every message says what was wrong and what to do; all are :class:`~study.errors.StudyError`
subclasses so that the CLI prints them as one line.
"""

from __future__ import annotations

from study.errors import DeviceError

__all__ = ["FriError", "FriGuardError", "FriPacketError", "FriTimeoutError"]


class FriError(DeviceError):
    """Base class of the FRI errors."""


class FriPacketError(FriError, ValueError):
    """A datagram is not a valid FRI 1.x packet (wrong size, datagram id or packet-size field)."""


class FriTimeoutError(FriError):
    """The KRC stopped sending (or never started) within the allowed time."""


class FriGuardError(FriError, ValueError):
    """A joint trajectory was refused before streaming (joint, velocity or RCM limits)."""
