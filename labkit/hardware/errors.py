"""Typed device errors: what went wrong on a link or in a reply, matched by type (never by message text).

All are `labkit.errors.DeviceError`s, so a caller that only wants "a device failed" catches that;
the rig's safe stop and the drivers' retries tell the kinds apart:

    LinkLost          the port itself failed (unplugged, closed, cannot open): reopen it
    ReplyTimeout      the device sent nothing within the timeout
    IncompleteReply   bytes arrived but not a whole reply; `partial` holds them
    GarbledReply      a whole reply arrived that does not parse; `reply` holds it
    StopNotConfirmed  a stop was sent but the device never confirmed it
"""

from __future__ import annotations

from ..errors import DeviceError


class LinkLost(DeviceError):
    """The serial link failed (open, read or write raised): the device is unreachable until reopened."""


class ReplyTimeout(DeviceError):
    """No byte of a reply arrived within the timeout."""


class IncompleteReply(ReplyTimeout):
    """Some bytes arrived but no complete reply within the timeout; `partial` holds those bytes."""

    def __init__(self, message: str, partial: bytes = b""):
        super().__init__(message)
        self.partial = partial


class GarbledReply(DeviceError):
    """A complete reply that does not parse (line noise, a wrong baud rate); `reply` holds it."""

    def __init__(self, message: str, reply: bytes | str = b""):
        super().__init__(message)
        self.reply = reply


class StopNotConfirmed(DeviceError):
    """A stop was commanded but the device did not confirm it (motion may continue)."""
