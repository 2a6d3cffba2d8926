"""What the operator asks of a running loop: the reference it flies and the requests it serves.

:class:`Reference` composes the pitch and yaw references of a tick: the profile's, at the
profile's own clock (which a ``pause`` freezes), with a value fixed or an offset added
through the control socket, and the pitch clamped to the soft limit on every tick
whatever composed it (clamped ticks are counted); the yaw reference is bounded like a
single request: a request that would compose it (or its offset) beyond
+-:data:`~aero_rt.runtime.profiles.MAX_PSI_REF_DEG` is refused, and every tick clamps it there.

:class:`Operator` serves the control requests (:mod:`aero_rt.streams.control` validates them):
``status`` reports the loop's live state; ``stop`` asks for an orderly stop; ``pause`` and
``resume`` freeze and continue the profile's clock (the controller keeps flying: the
reference holds); ``disturb`` injects into a simulated device now; ``reference`` ``set``
fixes a channel (deg), ``step`` adds to it, and a request that would take the pitch
reference within :data:`~aero_rt.model.config.REFERENCE_MARGIN_DEG` of the soft limit (the
room for the overshoot), now or at any time of the profile, is refused. A request that
cannot be served gets ``{"ok": False, "error": ...}``; serving never raises.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

from aero_rt.drivers.base import Disturbance
from aero_rt.model.config import REFERENCE_MARGIN_DEG
from aero_rt.runtime.profiles import MAX_PSI_REF_DEG

__all__ = ["Operator", "Profile", "Reference"]


class Profile(Protocol):
    """A reference profile: ``at(t_s) -> (theta_ref, psi_ref)``, rad."""

    def at(self, t_s: float) -> tuple[float, float]: ...


class Reference:
    """The reference a tick flies (see the module docstring).

    Parameters
    ----------
    profile : Profile
        The references over time, rad.
    limit_rad : float
        The pitch soft limit: the pitch reference never goes beyond it.
    """

    def __init__(self, profile: Profile, limit_rad: float) -> None:
        self.profile = profile
        self.limit = float(limit_rad)
        self.fixed = [math.nan, math.nan]  # a channel's value set by a request, or nan
        self.offset = [0.0, 0.0]  # added to the profile's by ``step`` requests
        self.paused = False
        self._pause_t = 0.0
        self._paused_total = 0.0
        #: ticks whose composed pitch reference was clamped to the soft limit
        self.clamped = 0
        self.psi_limit = math.radians(MAX_PSI_REF_DEG)

    def compose(self, t_s: float, fixed: list[float] | None = None,
                offset: list[float] | None = None) -> tuple[float, float]:
        """The reference at ``t_s`` from the profile, ``fixed`` and ``offset`` (not clamped)."""
        fixed = self.fixed if fixed is None else fixed
        offset = self.offset if offset is None else offset
        tp = (self._pause_t if self.paused else t_s) - self._paused_total
        th, ps = self.profile.at(tp)
        return (fixed[0] if not math.isnan(fixed[0]) else th + offset[0],
                fixed[1] if not math.isnan(fixed[1]) else ps + offset[1])

    def at(self, t_s: float) -> tuple[float, float]:
        """This tick's reference: composed, the pitch clamped to the soft limit (counted)."""
        th, ps = self.compose(t_s)
        lim = self.limit
        if not -lim <= th <= lim:  # whatever composed it: never past the limit
            th = lim if th > 0.0 else -lim
            self.clamped += 1
        plim = self.psi_limit
        if not -plim <= ps <= plim:
            ps = plim if ps > 0.0 else -plim
        return th, ps

    def reach(self, fixed: list[float], offset: list[float]) -> float:
        """The largest |pitch reference| the profile with ``fixed``/``offset`` can compose."""
        if not math.isnan(fixed[0]):
            return abs(fixed[0])
        top = getattr(self.profile, "max_abs_theta", None)
        if top is None:  # a profile that does not say: the per-tick clamp still holds
            return 0.0
        return float(top) + abs(offset[0])

    def pause(self, t_s: float) -> None:
        """Freeze the profile's clock at ``t_s``."""
        if not self.paused:
            self.paused, self._pause_t = True, t_s

    def resume(self, t_s: float) -> None:
        """Continue the profile's clock from where :meth:`pause` froze it."""
        if self.paused:
            self._paused_total += t_s - self._pause_t
            self.paused = False

    def request(self, cmd: dict[str, Any], t_s: float) -> dict[str, Any]:
        """Serve a ``reference`` request at ``t_s`` (see the module docstring)."""
        mode = cmd.get("mode")
        if mode not in ("set", "step"):
            return {"ok": False, "error": f"reference: mode {mode!r}: expected set or step"}
        lim = self.limit - math.radians(REFERENCE_MARGIN_DEG)  # room for the overshoot
        fixed, offset = list(self.fixed), list(self.offset)
        for ch, key in ((0, "theta_deg"), (1, "psi_deg")):
            v = cmd.get(key)
            if v is None:
                continue
            v = math.radians(float(v))
            if not math.isfinite(v):
                return {"ok": False, "error": f"reference: {key} must be a finite number"}
            if mode == "set":
                fixed[ch] = v
            elif math.isnan(fixed[ch]):
                offset[ch] += v
            else:
                fixed[ch] += v
        theta_now = self.compose(t_s, fixed, offset)[0]
        if abs(theta_now) >= lim:
            return {"ok": False,
                    "error": f"reference: pitch {math.degrees(theta_now):.1f} deg: expected "
                             f"within +-{math.degrees(lim):.1f} deg (the pitch soft limit less "
                             f"{REFERENCE_MARGIN_DEG:g} deg for the overshoot)"}
        reach = self.reach(fixed, offset)
        if reach >= lim:
            return {"ok": False,
                    "error": f"reference: the profile plus an offset of "
                             f"{math.degrees(offset[0]):+.1f} deg reaches "
                             f"{math.degrees(reach):.1f} deg: expected within "
                             f"+-{math.degrees(lim):.1f} deg (the pitch soft limit less "
                             f"{REFERENCE_MARGIN_DEG:g} deg for the overshoot) at every time"}
        psi_now = self.compose(t_s, fixed, offset)[1]
        plim = self.psi_limit
        psi_set = fixed[1] if not math.isnan(fixed[1]) else offset[1]
        if abs(psi_now) > plim or abs(psi_set) > plim:
            what = "set to" if not math.isnan(fixed[1]) else "offset by"
            return {"ok": False,
                    "error": f"reference: yaw {what} {math.degrees(psi_set):+.1f} deg, "
                             f"reference now {math.degrees(psi_now):+.1f} deg: expected within "
                             f"+-{MAX_PSI_REF_DEG:g} deg (the bound of a single request)"}
        self.fixed, self.offset = fixed, offset
        th, ps = self.compose(t_s)
        return {"ok": True, "theta_ref_deg": math.degrees(th), "psi_ref_deg": math.degrees(ps)}


class Operator:
    """Serves the control requests of a running loop (see the module docstring).

    Parameters
    ----------
    reference : Reference
        The reference the requests change.
    driver : aero_rt.drivers.base.AeroDriver
        Where ``disturb`` requests go (simulated devices only).
    status : callable
        ``status() -> dict``: the loop's live state, for ``status`` requests.
    """

    def __init__(self, reference: Reference, driver: Any,
                 status: Callable[[], dict[str, Any]]) -> None:
        self.reference = reference
        self.driver = driver
        self.status = status
        #: the loop's time, s, kept current by the loop (requests act at it)
        self.t_s = 0.0
        #: why an orderly stop was asked for ("" while none was)
        self.stop_requested = ""

    def handle(self, cmd: dict[str, Any]) -> dict[str, Any]:
        """Serve one request; never raises."""
        try:
            return self._handle(cmd)
        except Exception as exc:  # a bad request must never disturb the loop
            return {"ok": False, "error": f"{cmd.get('cmd', '?')}: {exc}"}

    def _handle(self, cmd: dict[str, Any]) -> dict[str, Any]:
        name = cmd.get("cmd")
        ref = self.reference
        if name == "status":
            return {"ok": True, **self.status()}
        if name == "stop":
            self.stop_requested = self.stop_requested or "stop command"
            return {"ok": True, "stopping": True}
        if name == "pause":
            ref.pause(self.t_s)
            return {"ok": True, "paused": True}
        if name == "resume":
            ref.resume(self.t_s)
            return {"ok": True, "paused": False}
        if name == "disturb":
            return self._disturb(cmd)
        if name == "reference":
            return ref.request(cmd, self.t_s)
        return {"ok": False, "error": f"unknown command {name!r}"}

    def _disturb(self, cmd: dict[str, Any]) -> dict[str, Any]:
        drv = self.driver
        if not getattr(drv, "supports_disturbances", False):
            return {"ok": False,
                    "error": f"disturb: driver {drv.describe()} cannot inject disturbances "
                             "(only simulated devices can; push the AERO by hand)"}
        d = Disturbance(str(cmd["kind"]), float(cmd["amplitude"]),
                        float(cmd.get("duration_s", 0.0)))
        drv.inject(d)
        return {"ok": True, "t_s": self.t_s, "kind": d.kind}
