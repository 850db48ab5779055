"""Errors every driver raises, so callers can tell a slow device from a gone one."""

from __future__ import annotations


class DeviceError(RuntimeError):
    """A device did something other than what was asked; the message says what."""


class DeviceTimeout(DeviceError):
    """The device did not answer within the time allowed."""


class DeviceDisconnected(DeviceError):
    """The device is not reachable (unplugged, port closed, window lost)."""


class DeviceProtocolError(DeviceError):
    """The device answered with something that is not a valid reply (garbage bytes)."""


class DeviceReplyError(DeviceError):
    """The device answered with an error code of its own (e.g. ProScan ``E,n``)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


class DeviceFrameTooLarge(DeviceError):
    """The camera would deliver a frame larger than the rig allows (``camera.max_frame_pixels``)."""
