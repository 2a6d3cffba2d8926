"""The supervisor's plausibility-of-motion rules (:class:`MotionRules`): the pitch rate,
the motion the voltages can make (eq. (14)), the motor against its axis, command chatter."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from aero_rt.model.config import SafetyConfig
from aero_rt.model.plant import PlantParams
from aero_rt.runtime.faults import FAULT_CHATTER, FAULT_IMPLAUSIBLE, FAULT_MOTION, FAULT_PITCH_RATE

__all__ = ["MotionRules"]


class _Window:
    """Readings of one axis while its motor is held at a large voltage of one sign: a
    preallocated ring of ``(t, y)`` samples."""

    __slots__ = ("count", "i", "n", "sign", "t", "t0", "y")

    def __init__(self, n: int) -> None:
        self.n = n
        self.t = [0.0] * n
        self.y = [0.0] * n
        self.i = 0
        self.count = 0
        self.sign = 0
        self.t0 = 0.0

    def start(self, sign: int, t0: float, y0: float) -> None:
        self.sign, self.t0, self.count, self.i = sign, t0, 0, 0
        self.push(t0, y0)

    def push(self, t: float, y: float) -> None:
        self.t[self.i] = t
        self.y[self.i] = y
        self.i = (self.i + 1) % self.n
        if self.count < self.n:
            self.count += 1


class _Chatter:
    """Running total variation of one motor voltage over the last ``n`` ticks; each time
    the ring wraps, the total restarts from the sum of the ring's entries accumulated as
    they were written (no drift, and no pass over the ring in one tick)."""

    __slots__ = ("count", "d", "fresh", "i", "n", "total", "v")

    def __init__(self, n: int) -> None:
        self.n = n
        self.d = [0.0] * n
        self.i = 0
        self.count = 0
        self.total = 0.0
        self.fresh = 0.0  # the entries written since the ring last wrapped
        self.v = 0.0

    def push(self, v: float) -> float:
        dv = abs(v - self.v)
        self.v = v
        i = self.i
        self.total += dv - self.d[i]
        self.d[i] = dv
        self.fresh += dv
        self.i = (i + 1) % self.n
        if self.i == 0:
            self.total, self.fresh = self.fresh, 0.0
        if self.count < self.n:
            self.count += 1
        return self.total



class MotionRules:
    """The motion rules (see the module docstring), on a supervisor's settings: its
    ``[safety]``, plant, period, voltage limit and pitch-rate limit (rad/s)."""

    cfg: SafetyConfig
    plant: PlantParams
    period_s: float
    voltage_limit: float
    pitch_rate_limit: float

    if TYPE_CHECKING:
        def trip(self, bits: int, reason: str) -> int: ...

    def _bind_motion(self) -> None:
        """Size the rules' windows for :attr:`period_s`; resets the motion watch."""
        cfg, period_s = self.cfg, self.period_s
        self.large_v = cfg.stall_fraction * self.voltage_limit
        self.stall_window = cfg.stall_window_s
        self.stall_progress = math.radians(cfg.stall_progress_deg)
        n = math.ceil(cfg.stall_window_s / period_s - 1e-9) + 2
        self._windows = (_Window(n), _Window(n))
        nc = max(1, round(cfg.chatter_window_s / period_s))
        self._chatter = (_Chatter(nc), _Chatter(nc))
        self.chatter_limit_v = cfg.chatter_v_per_s * nc * period_s
        self._prev_t = math.nan
        self._prev_y = [math.nan, math.nan]
        # the pitch rate over the span: a ring of (t, theta, psi, envelope up, down)
        self.rate_span = max(cfg.rate_span_s, self.period_s)
        nr = math.ceil(self.rate_span / period_s - 1e-9) + 1
        self._ring = [[0.0] * 5 for _ in range(nr)]
        self._ring_i = 0
        self._ring_n = 0
        p = self.plant
        self._jt = p.pitch_inertia
        top = ((abs(p.Kpp) + abs(p.Kpy)) * self.voltage_limit + p.m * p.g * p.l
               + cfg.motion_torque_nm) / p.Bp
        self._env = [top, top]  # nose-up, nose-down bounds, rad/s (start: the widest)

    # ------------------------------------------------------------------ pitch rate
    def check_rate(self, t_dev: float, theta: float, psi: float, v_pitch: float,
                   v_yaw: float) -> int:
        """The pitch-rate limit and the motion envelope of the voltages; trip bits or 0.

        The envelope is eq. (14)'s pitch equation bounded: ``(J_p + m l^2) theta'' = K_pp
        V_mp + K_py V_my - B_p theta' - m g l cos(theta) - m l^2 sin(theta) cos(theta)
        psi'^2 + tau`` with ``|tau| <= safety.motion_torque_nm``; the largest speed either
        way follows its target ``(+-(K_pp V_mp + K_py V_my - m g l cos theta) + |centrifugal|
        + tau_max) / B_p`` with the time constant ``(J_p + m l^2) / B_p``. ``t_dev``: the
        reading's driver time, s; ``theta``, ``psi``: the finite measurement, rad;
        ``v_pitch``, ``v_yaw``: the voltages applied since the previous reading, V.
        """
        ring, n = self._ring, len(self._ring)
        i = self._ring_i
        if self._ring_n and t_dev <= ring[(i - 1) % n][0]:
            return 0  # no new reading (the stale watchdog's business)
        p, cfg = self.plant, self.cfg
        # the envelope, advanced over the time since the previous reading
        dt = t_dev - ring[(i - 1) % n][0] if self._ring_n else 0.0
        psi_rate = 0.0
        if self._ring_n:
            prev = ring[(i - 1) % n]
            psi_rate = (psi - prev[2]) / max(dt, self.period_s)
        drive = p.Kpp * v_pitch + p.Kpy * v_yaw - p.m * p.g * p.l * math.cos(theta)
        spare = (abs(p.m * p.l * p.l * math.sin(theta) * math.cos(theta)) * psi_rate * psi_rate
                 + cfg.motion_torque_nm)
        decay = math.exp(-dt * p.Bp / self._jt)
        env = self._env
        for d, target in ((0, (drive + spare) / p.Bp), (1, (spare - drive) / p.Bp)):
            env[d] = target + (env[d] - target) * decay
        slot = ring[i]
        slot[0], slot[1], slot[2], slot[3], slot[4] = t_dev, theta, psi, env[0], env[1]
        self._ring_i = (i + 1) % n
        had = self._ring_n
        self._ring_n = min(had + 1, n)
        if had < n - 1:
            return 0  # not yet a span of readings
        old = ring[self._ring_i] if had >= n else ring[0]
        span = t_dev - old[0]
        if span < self.rate_span - 1e-9:
            return 0
        rate = (theta - old[1]) / span
        if abs(rate) > self.pitch_rate_limit:
            return self.trip(
                FAULT_PITCH_RATE,
                f"pitch rate {math.degrees(rate):+.0f} deg/s over {span * 1e3:.0f} ms beyond "
                f"{cfg.pitch_rate_limit_deg_s:g} deg/s, faster than the AERO flies: a jump of "
                "the pitch count (encoder, panel restart) or a blow",
            )
        d = 0 if rate > 0.0 else 1
        bound = cfg.motion_margin * max(env[d], old[3 + d], 0.0)
        if abs(rate) > bound:
            way = ("nose-up", "nose-down")[d]
            return self.trip(
                FAULT_IMPLAUSIBLE,
                f"pitch moved {math.degrees(rate):+.0f} deg/s {way} over {span * 1e3:.0f} ms "
                f"with the motors at {v_pitch:+.1f} / {v_yaw:+.1f} V, beyond the "
                f"{math.degrees(bound):.0f} deg/s they can make (safety.motion_margin "
                f"{cfg.motion_margin:g}, motion_torque_nm {cfg.motion_torque_nm:g}): the "
                "pitch reading jumped (encoder glitch, panel restart) or its counts per "
                "revolution are too small",
            )
        return 0

    # ------------------------------------------------------------------ motion
    def check_motion(self, t_s: float, theta: float, psi: float, v_pitch: float,
                     v_yaw: float) -> int:
        """The motor-against-its-axis rule and the chatter detector, for the finite
        measurement ``theta``, ``psi`` (rad) at loop time ``t_s`` (s) under the voltages
        applied at the previous tick (V); trip bits or 0."""
        bits = 0
        large = self.large_v
        prev_t = self._prev_t
        for axis, y, v in ((0, theta, v_pitch), (1, psi, v_yaw)):
            c = self._chatter[axis]
            if c.push(v) > self.chatter_limit_v and c.count == c.n:
                bits |= self._chatter_trip(axis, c.total)
            w = self._windows[axis]
            s = 1 if v >= large else (-1 if v <= -large else 0)
            if s == 0 or prev_t != prev_t:
                w.sign = 0
            else:
                if s != w.sign:
                    w.start(s, prev_t, self._prev_y[axis])
                w.push(t_s, y)
                if t_s - w.t0 >= self.stall_window - 1e-9:
                    bits |= self._judge(axis, w, t_s, y, v)
            self._prev_y[axis] = y
        self._prev_t = t_s
        return bits

    def _judge(self, axis: int, w: _Window, t_s: float, y: float, v: float) -> int:
        s = w.sign
        lo = t_s - self.stall_window - 1e-9
        y_min = y_max = y
        t_first, y_first = t_s, y
        for j in range(w.count):
            tj = w.t[j]
            if tj < lo:
                continue
            yj = w.y[j]
            y_min = min(y_min, yj)
            y_max = max(y_max, yj)
            if tj < t_first:
                t_first, y_first = tj, yj
        progress = (y - y_min) if s > 0 else (y_max - y)
        if progress >= self.stall_progress:
            return 0
        name = ("pitch", "yaw")[axis]
        win = f"{t_s - t_first:.2f} s"
        net = s * (y - y_first)
        if y_max == y_min:
            why = (f"{name} reading unchanged at {math.degrees(y):.1f} deg for {win} with the "
                   f"{name} motor at {v:+.1f} V: stuck encoder, or the {name} held (on a stop, "
                   "by hand)")
        elif net <= -self.stall_progress:
            why = (f"{name} moved {math.degrees(s * net):+.1f} deg in {win} against the {name} "
                   f"motor at {v:+.1f} V: {name} encoder sign reversed, or pushed harder than "
                   "the motor")
        else:
            why = (f"{name} moved only {math.degrees(progress):.2f} deg its way in {win} with "
                   f"the {name} motor at {v:+.1f} V (expected "
                   f"{self.cfg.stall_progress_deg:g} deg): held on a stop, jammed or stuck")
        w.sign = 0
        return self.trip(FAULT_MOTION, why)

    def _chatter_trip(self, axis: int, total: float) -> int:
        name = ("pitch", "yaw")[axis]
        win = self.cfg.chatter_window_s
        return self.trip(
            FAULT_CHATTER,
            f"{name} voltage chatter: {total:.0f} V of change in {win:g} s ("
            f"{total / win:.0f} V/s, limit {self.cfg.chatter_v_per_s:g} V/s)",
        )

