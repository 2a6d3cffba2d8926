"""The driver error family: every backend raises these, and every message says what to check."""

from __future__ import annotations

__all__ = [
    "DeviceMissing",
    "DriverError",
    "DriverNotActive",
    "DriverNotSupported",
    "DriverTimeout",
    "ProtocolError",
    "UnknownDriver",
]


class DriverError(OSError):
    """Base of all driver errors (an ``OSError``, like pyserial's ``SerialException``)."""


class DriverTimeout(DriverError):
    """The device did not answer in time (check the cable, the port, the bridge's power)."""


class DriverNotActive(DriverError):
    """A command was sent while the driver was not active (call ``activate()`` first)."""


class DeviceMissing(DriverError):
    """The device or its SDK cannot be found (check the port name, permissions, SDK install)."""


class ProtocolError(DriverError):
    """The device answered with something that does not fit the protocol (CRC, length, IDs)."""


class DriverNotSupported(DriverError):
    """The backend cannot do this (e.g. injecting a disturbance into real hardware)."""


class UnknownDriver(DriverError):
    """No backend is registered under the requested name."""
