"""The tick record: one type shared by the recorder (CSV), the ZeroMQ stream, the Rerun
bridge and the summary, so that every field is named, typed and documented once.

:data:`FIELDS` lists ``(name, numpy dtype, unit, description)``; :data:`RECORD_DTYPE` is
the matching structured dtype, used for the loop's preallocated record buffer.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FIELDS", "FIELD_NAMES", "RECORD_DTYPE", "SCHEMA_VERSION"]

#: Bumped whenever a field is added, removed or changes meaning.
SCHEMA_VERSION = 5

FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("t_s", "f8", "s", "time since the loop started (device time on the lockstep sim)"),
    ("tick", "i8", "", "tick index k on the deadline grid t0 + k T"),
    ("theta", "f8", "rad", "measured pitch (NaN on the row of a failed read)"),
    ("psi", "f8", "rad", "measured yaw (multi-turn; NaN on the row of a failed read)"),
    ("theta_ref", "f8", "rad", "pitch reference"),
    ("psi_ref", "f8", "rad", "yaw reference"),
    ("v_pitch", "f8", "V", "pitch motor voltage actually applied (after clamping; NaN when "
     "the device did not acknowledge the write)"),
    ("v_yaw", "f8", "V", "yaw motor voltage actually applied (after clamping; NaN when the "
     "device did not acknowledge the write)"),
    ("i_s", "i4", "", "active controller index I_s (1-based, eq. 13/29)"),
    ("d_pitch", "f8", "N m", "external pitch torque applied by the simulator (0 on hardware)"),
    ("d_yaw", "f8", "N m", "external yaw torque applied by the simulator (0 on hardware)"),
    ("kick", "f8", "rad/s", "pitch-rate kick the simulator applied since the previous tick "
     "(0 on other ticks and on hardware)"),
    ("late_us", "f8", "us", "wake-up lateness behind the tick's deadline"),
    ("compute_us", "f8", "us", "time from wake-up to the write returning"),
    ("write_us", "f8", "us", "time from wake-up to the write being issued to the driver "
     "(NaN on a tick that wrote nothing)"),
    ("missed", "i4", "", "periods skipped before this tick (overrun)"),
    ("fault", "i4", "", "controller/safety fault bits (0 = none), and the operator-stop "
     "status bits on the rows of an orderly stop (aero_rt.safety)"),
    ("drops", "i8", "", "telemetry messages dropped so far (never blocks the tick)"),
    ("period_us", "f8", "us", "wake-up to wake-up time since the previous tick (0 on the first)"),
    ("wire_errors", "i8", "", "driver transactions with no valid reply so far (0 with no wire)"),
)

FIELD_NAMES: tuple[str, ...] = tuple(f[0] for f in FIELDS)
RECORD_DTYPE = np.dtype([(name, dt) for name, dt, _, _ in FIELDS])
