"""``aero-rt emulate``: a simulated AERO behind the bridge protocol (deploy/bridge.md) on a
pseudo-terminal, in real time until Ctrl-C, SIGTERM or ``--duration``, for ``aero-rt run
--driver qflex2-serial://PATH``; wire faults injected on request.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from typing import Any

from aero_rt.model.config import MAX_COUNTS_PER_REV, MAX_NOISE_DEG, MIN_COUNTS_PER_REV
from aero_rt.runtime.errors import AeroRtError

__all__ = ["HELP", "add_arguments", "run"]

HELP = "serve a simulated AERO on a pseudo-terminal through the bridge protocol (Ctrl-C stops)"

_RATES = ("crc_error_rate", "drop_rate", "delay_rate", "garbage_rate")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``aero-rt emulate``."""
    from aero_rt.model.config import config_help

    p.add_argument("--config", metavar="FILE|NAME", help=config_help())
    p.add_argument("--seed", type=int, default=0, metavar="N",
                   help="seed of the simulator's noise and of the fault draws (default 0)")
    p.add_argument("--noise-deg", type=float, metavar="X", help="sensor noise std, deg")
    p.add_argument("--theta0-deg", type=float, metavar="X",
                   help="pitch the emulated AERO rests at, deg (default: [rig] rest_pitch_deg)")
    p.add_argument("--scale", action="append", default=[], metavar="PARAM=FACTOR",
                   help="perturb the emulated plant: a factor on a Table 1 parameter, e.g. "
                   "Kpp=0.85 (repeatable; as sim://'s scale_<param>)")
    p.add_argument("--pitch-cpr", type=int, default=2048, metavar="N",
                   help="pitch encoder counts/rev (default 2048, AERO gen 1)")
    p.add_argument("--yaw-cpr", type=int, default=4096, metavar="N",
                   help="yaw encoder counts/rev (default 4096, AERO gen 1)")
    f = p.add_argument_group("wire faults (rates are per reply, 0..1)")
    f.add_argument("--crc-error-rate", type=float, default=0.0, metavar="P",
                   help="replies sent with a corrupted CRC")
    f.add_argument("--drop-rate", type=float, default=0.0, metavar="P", help="replies not sent")
    f.add_argument("--delay-rate", type=float, default=0.0, metavar="P", help="replies sent late")
    f.add_argument("--delay-ms", type=float, default=50.0, metavar="X",
                   help="how late a delayed reply is, ms (default 50)")
    f.add_argument("--garbage-rate", type=float, default=0.0, metavar="P",
                   help="replies preceded by random bytes")
    f.add_argument("--stall-after", type=float, metavar="S",
                   help="stop answering S seconds after the first host message (the port stays "
                   "open)")
    f.add_argument("--stuck-pitch-after", type=float, metavar="S",
                   help="a stuck pitch encoder: its counter stops S seconds after the first "
                   "transfer")
    f.add_argument("--pitch-jump-deg", type=float, metavar="D",
                   help="the pitch counter jumps by D deg at --jump-at (the helicopter does not "
                   "move)")
    f.add_argument("--jump-at", type=float, metavar="S",
                   help="when the pitch counter jumps, S seconds after the first transfer")
    f.add_argument("--panel-reset-at", type=float, metavar="S",
                   help="the panel restarts S seconds after the first transfer: its counters "
                   "read 0 again (the bridge's clock keeps running)")
    f.add_argument("--vanish-after", type=float, metavar="S",
                   help="close the port S seconds after the first host message, as a pulled "
                   "cable would")
    p.add_argument("--rt", choices=("auto", "fifo", "none"), default="auto",
                   help="real-time policy of the emulator (default auto: SCHED_FIFO when "
                   "allowed, like the loop; a real bridge is a microcontroller that never "
                   "waits for a CPU)")
    p.add_argument("--rt-priority", type=int, default=85, metavar="N",
                   help="SCHED_FIFO priority (default 85: above the loop's 80, as hardware is)")
    from aero_rt.commands.options import add_duration

    add_duration(p, "how long to serve, s (default: until Ctrl-C)")
    p.add_argument("--link", metavar="PATH",
                   help="also make PATH a symbolic link to the terminal (removed on exit)")


def _faults(args: argparse.Namespace) -> Any:
    from aero_rt.drivers.emulator import WireFaults

    for name in _RATES:
        v = getattr(args, name)
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise AeroRtError(f"--{name.replace('_', '-')} {v:g}: expected a probability "
                              "from 0 to 1")
    for opt, v in (("--delay-ms", args.delay_ms), ("--stall-after", args.stall_after),
                   ("--vanish-after", args.vanish_after),
                   ("--stuck-pitch-after", args.stuck_pitch_after),
                   ("--jump-at", args.jump_at), ("--panel-reset-at", args.panel_reset_at)):
        if v is not None and not (math.isfinite(v) and v >= 0.0):
            raise AeroRtError(f"{opt} {v:g}: expected a number >= 0")
    if (args.pitch_jump_deg is None) != (args.jump_at is None):
        raise AeroRtError("--pitch-jump-deg and --jump-at: expected both or neither")
    if args.pitch_jump_deg is not None and not (math.isfinite(args.pitch_jump_deg)
                                                and abs(args.pitch_jump_deg) <= 360.0):
        raise AeroRtError(f"--pitch-jump-deg {args.pitch_jump_deg:g}: expected -360 to 360 deg")
    for opt, n in (("--pitch-cpr", args.pitch_cpr), ("--yaw-cpr", args.yaw_cpr)):
        if not MIN_COUNTS_PER_REV <= n <= MAX_COUNTS_PER_REV:
            raise AeroRtError(f"{opt} {n}: expected an integer from {MIN_COUNTS_PER_REV} to "
                              f"{MAX_COUNTS_PER_REV}")
    if args.noise_deg is not None and not (math.isfinite(args.noise_deg)
                                           and 0.0 <= args.noise_deg <= MAX_NOISE_DEG):
        raise AeroRtError(f"--noise-deg {args.noise_deg:g}: expected a number from 0 to "
                          f"{MAX_NOISE_DEG:g} deg")
    if args.seed < 0:
        raise AeroRtError(f"--seed {args.seed}: expected an integer >= 0")
    if not 1 <= args.rt_priority <= 99:
        raise AeroRtError(f"--rt-priority {args.rt_priority}: expected an integer from 1 to 99")
    return WireFaults(
        crc_error_rate=args.crc_error_rate, drop_rate=args.drop_rate,
        delay_rate=args.delay_rate, delay_s=args.delay_ms * 1e-3,
        garbage_rate=args.garbage_rate, stall_after_s=args.stall_after,
        vanish_after_s=args.vanish_after,
    )


def _scales(specs: list[str]) -> dict[str, float]:
    from aero_rt.drivers.sim_url import PLANT_PARAMETER_NAMES

    out: dict[str, float] = {}
    for spec in specs:
        name, _, text = spec.partition("=")
        try:
            factor = float(text)
        except ValueError:
            factor = math.nan
        if name not in PLANT_PARAMETER_NAMES or not (math.isfinite(factor) and factor > 0.0):
            raise AeroRtError(f"--scale {spec!r}: expected PARAM=FACTOR with PARAM one of "
                              f"{' '.join(PLANT_PARAMETER_NAMES)} and a factor > 0")
        out[name] = factor
    return out


def run(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C, SIGTERM, ``--duration`` or a ``--vanish-after``; exit code 0."""
    from aero_rt.drivers.emulator import AeroNodes, BridgeEmulator, PtyEmulator
    from aero_rt.drivers.sim import SimDriver
    from aero_rt.model.config import load_config
    from aero_rt.runtime.loop import driver_context
    from aero_rt.runtime.rtpolicy import apply_policy, restore

    faults = _faults(args)
    cfg = load_config(args.config)
    initial = {} if args.theta0_deg is None else {"theta0": math.radians(args.theta0_deg)}
    sim = SimDriver.from_context(driver_context(cfg, seed=args.seed), realtime=True,
                                 noise_std_deg=args.noise_deg, scales=_scales(args.scale),
                                 **initial)
    nodes = AeroNodes(sim, pitch_cpr=args.pitch_cpr, yaw_cpr=args.yaw_cpr,
                      stuck_pitch_after_s=args.stuck_pitch_after,
                      pitch_jump_deg=args.pitch_jump_deg or 0.0, jump_after_s=args.jump_at,
                      panel_reset_after_s=args.panel_reset_at)
    emu = PtyEmulator(BridgeEmulator(nodes, faults, seed=args.seed))
    out = sys.stdout
    if args.link:
        try:
            if os.path.islink(args.link):
                os.unlink(args.link)
            os.symlink(emu.path, args.link)
        except OSError as exc:
            emu.stop()
            raise AeroRtError(f"--link {args.link}: cannot create the link ({exc.strerror})") \
                from None
    print(f"aero-rt emulate: emulated AERO on {emu.path} (drive it with --driver "
          f"qflex2-serial://{emu.path}); Ctrl-C to stop", file=out, flush=True)
    active = [f"{n.replace('_', ' ')} {getattr(faults, n):g}" for n in _RATES
              if getattr(faults, n)]
    if faults.delay_rate:
        active.append(f"delay {faults.delay_s * 1e3:g} ms")
    if faults.stall_after_s is not None:
        active.append(f"stall after {faults.stall_after_s:g} s")
    if faults.vanish_after_s is not None:
        active.append(f"vanish after {faults.vanish_after_s:g} s")
    if args.stuck_pitch_after is not None:
        active.append(f"pitch encoder stuck after {args.stuck_pitch_after:g} s")
    if args.jump_at is not None:
        active.append(f"pitch counter jumps {args.pitch_jump_deg:+g} deg at {args.jump_at:g} s")
    if args.panel_reset_at is not None:
        active.append(f"panel restarts at {args.panel_reset_at:g} s")
    print(f"aero-rt emulate: faults: {', '.join(active) or 'none'}", file=out, flush=True)
    rt = apply_policy(args.rt, priority=args.rt_priority, memory_lock=True)
    print(f"aero-rt emulate: scheduling: {rt.describe()}", file=out, flush=True)

    old = {s: signal.signal(s, lambda *_: emu.request_stop())
           for s in (signal.SIGINT, signal.SIGTERM)}
    timer = None
    if args.duration is not None:
        timer = threading.Timer(args.duration, emu.request_stop)
        timer.daemon = True
        timer.start()
    t0 = time.monotonic()
    amps_on = False
    try:
        emu.serve(until_vanished=True)
        amps_on = nodes.amplifiers_on
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if timer is not None:
            timer.cancel()
        emu.stop()
        restore()  # the normal scheduler again, memory unlocked: run in-process, it goes on
        if args.link and os.path.islink(args.link):
            os.unlink(args.link)
    how = "port closed (vanish)" if emu.vanished else "stopped"
    print(f"aero-rt emulate: {how} after {time.monotonic() - t0:.1f} s: "
          f"{emu.bridge.stats.summary()}; amplifiers {'on' if amps_on else 'off'} at exit",
          file=out, flush=True)
    return 0
