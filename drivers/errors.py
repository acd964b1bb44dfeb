"""Typed device errors: what went wrong and what to do, in the message."""

from __future__ import annotations


class DeviceError(RuntimeError):
    """Base of every driver error."""


class SdkMissingError(DeviceError):
    """The vendor SDK cannot be imported (not installed, or a system library missing)."""


class DeviceNotFoundError(DeviceError):
    """No device matches the request (serial number, count) right now."""


class DeviceNotConnectedError(DeviceError):
    """A read or a query on a device that is not connected (never connected, or closed)."""


class DeviceAlreadyConnectedError(DeviceError):
    """`connect()` on a device that is already connected."""


class DeviceLostError(DeviceError):
    """A connected device stopped delivering (USB drop, cable, power); the driver reconnects."""


class StaleFrameError(DeviceError):
    """The newest frame is older than the caller allows: it is never handed out as fresh."""


class FrameTimeoutError(DeviceError):
    """No new frame arrived within the caller's timeout."""
