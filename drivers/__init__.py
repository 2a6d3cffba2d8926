"""AERO drivers: the contract (:mod:`aero_rt.drivers.base`), the error family and the backends."""

from aero_rt.drivers.base import AeroDriver, Disturbance, DriverState, Measurement
from aero_rt.drivers.errors import (
    DeviceMissing,
    DriverError,
    DriverNotActive,
    DriverNotSupported,
    DriverTimeout,
    ProtocolError,
    UnknownDriver,
)
from aero_rt.drivers.registry import open_driver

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
