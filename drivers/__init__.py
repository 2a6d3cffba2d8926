"""AERO drivers: the contract (:mod:`drivers.base`), the error family and the backends."""

from drivers.base import AeroDriver, Disturbance, DriverState, Measurement
from drivers.errors import (
    DeviceMissing,
    DriverError,
    DriverNotActive,
    DriverNotSupported,
    DriverTimeout,
    ProtocolError,
    UnknownDriver,
)
from drivers.registry import open_driver

__all__ = [
    "AeroDriver",
    "DeviceMissing",
    "Disturbance",
    "DriverError",
    "DriverNotActive",
    "DriverNotSupported",
    "DriverState",
    "DriverTimeout",
    "Measurement",
    "ProtocolError",
    "UnknownDriver",
    "open_driver",
]
