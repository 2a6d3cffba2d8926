"""What the operator asks of a running loop: the reference it flies and the requests it serves.

:class:`Reference` composes a tick's references (the profile's at its own clock, which
``pause`` freezes, a fixed value or an offset by request), the pitch clamped to the soft
limit every tick, the yaw to +-:data:`~aero_rt.runtime.profiles.MAX_PSI_REF_DEG`.
:class:`Operator` serves the control requests and never raises (a refusal is ``{"ok": False,
"error": ...}``); a pitch reference that could come within
:data:`~aero_rt.model.config.REFERENCE_MARGIN_DEG` of the soft limit is refused.
:class:`BankSwap` prepares another bank off the tick, for the loop to take over bumplessly.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Protocol

from aero_rt.drivers.base import Disturbance
from aero_rt.model.config import REFERENCE_MARGIN_DEG, BankConfig
from aero_rt.runtime.profiles import MAX_PSI_REF_DEG

__all__ = ["PREPARE_LIMIT_S", "BankSwap", "Operator", "Profile", "Reference", "below_the_loop"]

#: Longest a bank's preparation may take, s; a slower one is refused (nothing switched).
PREPARE_LIMIT_S = 10.0
#: Stack of the preparation thread, bytes (JSON parsing and the checks need far less).
PREPARE_STACK_BYTES = 1 << 20


class Profile(Protocol):
    """A reference profile: ``at(t_s) -> (theta_ref, psi_ref)``, rad."""

    def at(self, t_s: float) -> tuple[float, float]: ...


class Reference:
    """The reference a tick flies (see the module docstring): ``profile``'s (rad), the pitch
    never beyond ``limit_rad``, the soft limit."""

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


def below_the_loop() -> None:
    """Lower the calling thread, started by the loop's thread with its SCHED_FIFO or SCHED_RR
    priority, to one priority below it (nothing under another policy). The loop then
    preempts it at once on its CPU and takes the GIL from it within a switch interval, and
    nothing under the normal scheduler (a CPU hog) preempts it while it holds the GIL. At
    the loop's own priority it would hold the loop off its CPU until it blocks."""
    policy = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
    if policy in (os.SCHED_FIFO, os.SCHED_RR):
        prio = os.sched_getparam(0).sched_priority
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, os.sched_param(max(prio - 1, 1)))


class BankSwap:
    """Another bank into the flying loop (see the module docstring).

    A bank for another ``period_s`` (s) or voltage limit than ``bank_cfg``'s is refused;
    ``flying()`` is the bank flying now; ``lockstep`` prepares within the request instead of
    a thread. :attr:`ready` is ``(bank, path, reply future, prepare_s)`` of a prepared bank
    until the loop takes it over; :attr:`history` lists which bank flew from when,
    ``{"tick", "t_s", "kind", "bank"}``.
    """

    def __init__(self, period_s: float, bank_cfg: BankConfig | None, flying: Callable[[], Any],
                 lockstep: bool, first: str = "") -> None:
        self.period_s = float(period_s)
        self.bank_cfg = bank_cfg
        self.flying = flying
        self.lockstep = bool(lockstep)
        self.ready: tuple[Any, str, Future[dict[str, Any]], float] | None = None
        self._busy: Future[dict[str, Any]] | None = None
        self.history: list[dict[str, Any]] = [
            {"tick": 0, "t_s": 0.0, "kind": str(getattr(flying(), "kind", "?")), "bank": first}]

    def request(self, cmd: dict[str, Any]) -> dict[str, Any] | Future[dict[str, Any]]:
        """Serve a ``bank`` request: a refusal now, or the future of its reply."""
        if self.bank_cfg is None:
            return {"ok": False, "error": "bank: this loop was built without its [bank] "
                                          "config; expected a loop from `aero-rt run`"}
        if self._busy is not None and not self._busy.done():
            return {"ok": False, "error": "bank: another bank is being prepared or waits for "
                                          "its tick; expected one at a time"}
        path = str(cmd["path"])
        fut: Future[dict[str, Any]] = Future()
        self._busy = fut
        if self.lockstep:
            self._prepare(path, fut)
        else:
            # a small stack: under mlockall(MCL_FUTURE) the creating thread (the loop's)
            # faults every page of the new thread's stack in (8 MiB by default: 2048
            # faults, a tick 11-19 ms late)
            was = threading.stack_size(PREPARE_STACK_BYTES)
            try:
                threading.Thread(target=self._prepare, args=(path, fut), name="aero-rt bank",
                                 daemon=True).start()
            finally:
                threading.stack_size(was)
        return fut

    def load(self, path: str) -> Any:
        """The checked bank of ``path``, built to run after the flying bank. Raises
        :class:`~aero_rt.controllers.errors.BankFileError` (one line) for a bank refused."""
        from aero_rt.controllers.bank import SwitchedBank
        from aero_rt.controllers.bankfile import load_bank
        from aero_rt.controllers.errors import BankFileError

        if self.bank_cfg is None:
            raise BankFileError(f"bank file {path}: this loop was built without its [bank] "
                                "config; expected a loop from `aero-rt run`")
        data = load_bank(path, expected_period_s=self.period_s)
        limit = data.data.get("config", {}).get("bank", {}).get("voltage_limit")
        ours = float(self.bank_cfg.voltage_limit)
        if not isinstance(limit, int | float) or not math.isclose(limit, ours, rel_tol=1e-9):
            raise BankFileError(f"bank file {path}: designed for a voltage limit of {limit!r} "
                                f"V, the loop flies {ours:g} V")
        bank = SwitchedBank.from_data(data.data, self.bank_cfg, self.period_s)
        bank.prepare_takeover(self.flying())
        return bank

    def _prepare(self, path: str, fut: Future[dict[str, Any]]) -> None:
        below_the_loop()
        t0 = time.monotonic()
        try:
            bank = self.load(path)
        except Exception as exc:  # a refusal names the file and what is wrong, in one line
            text = " ".join(str(exc).split())[:300]
            fut.set_result({"ok": False,
                            "error": text if text.startswith("bank") else f"bank: {text}"})
            return
        took = time.monotonic() - t0
        if took > PREPARE_LIMIT_S:
            fut.set_result({"ok": False, "error": f"bank: {path}: preparing it took {took:.1f} "
                                                  f"s, expected at most {PREPARE_LIMIT_S:g} s"})
            return
        self.ready = (bank, str(Path(path)), fut, took)

    def taken(self, tick: int, t_s: float, bank: Any, path: str,
              fut: Future[dict[str, Any]], took: float) -> None:
        """The loop took ``bank`` over at ``tick``: the history and the reply."""
        self.history.append({"tick": tick, "t_s": t_s, "kind": bank.kind, "bank": path})
        fut.set_result({"ok": True, "tick": tick, "t_s": t_s, "kind": bank.kind,
                        "points": bank.n_points, "prepare_ms": took * 1e3})

    def refuse_ready(self, why: str) -> None:
        """Drop the prepared bank (the run stops or ended): its reply says why."""
        ready, self.ready = self.ready, None
        if ready is not None:
            ready[2].set_result({"ok": False, "error": f"bank: {ready[1]}: {why}"})


class Operator:
    """Serves the control requests of a running loop (see the module docstring): on
    ``reference``, into ``driver`` (``disturb``: simulated devices only), ``status()`` for
    the live state, and ``banks`` for ``bank`` requests (refused without one)."""

    def __init__(self, reference: Reference, driver: Any,
                 status: Callable[[], dict[str, Any]], banks: BankSwap | None = None) -> None:
        self.reference = reference
        self.driver = driver
        self.status = status
        self.banks = banks
        #: the loop's time, s, kept current by the loop (requests act at it)
        self.t_s = 0.0
        #: why an orderly stop was asked for ("" while none was)
        self.stop_requested = ""

    def handle(self, cmd: dict[str, Any]) -> dict[str, Any] | Future[dict[str, Any]]:
        """Serve one request; never raises. A ``bank`` request may answer with the future
        of its reply (sent once the switch is made)."""
        try:
            return self._handle(cmd)
        except Exception as exc:  # a bad request must never disturb the loop
            return {"ok": False, "error": f"{cmd.get('cmd', '?')}: {exc}"}

    def _handle(self, cmd: dict[str, Any]) -> dict[str, Any] | Future[dict[str, Any]]:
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
        if name == "bank":
            if self.banks is None:
                return {"ok": False, "error": "bank: this loop cannot switch banks"}
            return self.banks.request(cmd)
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
