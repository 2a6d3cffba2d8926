"""The controller kinds: LQR-I and PID baselines beside the DNRC.

Design figures are checked against independent computations (python-control's ``dlqr``
on the same augmented model; the closed-loop characteristic polynomial of the PID loop
multiplied out with numpy). The closed-loop checks fly every kind through the same loop
code as ``aero-rt run`` (:func:`aero_rt.analysis.scenario.simulate`, lockstep) and ask of the
baselines what the DNRC's tests ask of it: bumpless switching, anti-windup at saturation,
0 V on a trip, a file that ``aero-rt run --bank`` flies.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import control as ct
import numpy as np
import pytest
from aero_rt.controllers import lqri, pid
from aero_rt.controllers.bank import SwitchedBank
from aero_rt.controllers.bankfile import check_bank_data, load_bank, save_bank
from aero_rt.controllers.baseline import loop_model, rate_filter
from aero_rt.controllers.design import design_bank, design_hash
from aero_rt.controllers.errors import BankFileError, DesignError

from aero_rt.analysis import metrics
from aero_rt.analysis.scenario import simulate
from aero_rt.commands.report import antiwindup_profile
from aero_rt.model.config import BankConfig, Config, load_config
from aero_rt.runtime.profiles import DEFAULT_DISTURBANCE, paper_profile, parse_disturbances

T = 0.02
BASELINES = ("lqri", "pid")
KINDS = ("dnrc", *BASELINES)  # the kinds the project ships


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config(None)


@pytest.fixture(scope="module")
def banks(cfg: Config) -> dict[str, Any]:
    return {kind: check_bank_data(design_bank(cfg, method=kind)) for kind in KINDS}


def _with_bank(cfg: Config, **opts: Any) -> Config:
    return dataclasses.replace(cfg, bank=dataclasses.replace(cfg.bank, **opts))


# ---------------------------------------------------------------------- design


@pytest.mark.parametrize("u_eq", ["design", "reference", "measured"])
@pytest.mark.parametrize("decouple", ["none", "static"])
def test_loop_model_is_the_jacobian_of_the_loop_that_flies(cfg: Config, u_eq: str,
                                                           decouple: str) -> None:
    """The loop the baseline's feedback sees, ``x' = f(x, u_ff(x) + Dec u)`` (eq. 14 with the
    feedforward of eq. 19 and the decoupler of the run-time bank), differentiated by central
    differences at the equilibrium: ``loop_model``'s ``A`` and ``B``."""
    from aero_rt.model.plant import dynamics, equilibrium

    th = math.radians(25.0)
    p = cfg.plant
    g = -p.Kyp / p.Kyy if decouple == "static" else 0.0
    x_eq, u_pt = equilibrium(th, p)

    def flown(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        ff = equilibrium(float(x[0]), p)[1] if u_eq == "measured" else u_pt
        return dynamics(x, ff + np.array([u[0], u[1] + g * u[0]]), p)

    h = 1e-6
    A = np.column_stack([(flown(x_eq + h * e, np.zeros(2)) - flown(x_eq - h * e, np.zeros(2)))
                         / (2 * h) for e in np.eye(4)])
    B = np.column_stack([(flown(x_eq, h * e) - flown(x_eq, -h * e)) / (2 * h)
                         for e in np.eye(2)])
    m = loop_model(th, p, u_eq, decouple)
    np.testing.assert_allclose(m.A, A, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(m.B, B, rtol=1e-6, atol=1e-6)
    # the premise: the measured feedforward removes the gravity stiffness, the point's keeps it
    assert (abs(m.A[2, 0]) < 1e-9) == (u_eq == "measured")


def test_rate_filter_reads_a_ramp_exactly() -> None:
    """The discrete rate estimate of a ramp ``y = v t`` settles on ``v`` (the continuous gain
    ``a`` would read 1.58 ``v`` at ``a T = 1``), for a slow and a fast filter."""
    v = 0.7
    for a in (5.0, 50.0, 500.0):
        phi, gain = rate_filter(a, T)
        xf, est = 0.0, 0.0
        for k in range(400):
            y = v * k * T
            est = gain * (y - xf)
            xf = phi * xf + (1.0 - phi) * y
        assert est == pytest.approx(v, rel=1e-9)


def test_lqri_gain_is_python_controls_dlqr(cfg: Config) -> None:
    """The same augmented model (eq. 22 with the kind's feedforward in the loop, plus the
    error integrals, ZOH at T), python-control's ``dlqr``: the same gain."""
    th = math.radians(25.0)
    lq = cfg.design.lqri
    m = loop_model(th, cfg.plant, lq.u_eq, lq.decouple)
    Aa = np.block([[m.A, np.zeros((4, 2))], [-m.C, np.zeros((2, 2))]])
    Ba = np.vstack([m.B, np.zeros((2, 2))])
    sysd = ct.c2d(ct.ss(Aa, Ba, np.eye(6), np.zeros((6, 2))), T, "zoh")
    K, _, _ = ct.dlqr(sysd.A, sysd.B, np.diag(cfg.design.lqri.q), np.diag(cfg.design.lqri.r))
    got = np.asarray(lqri.design_point(th, cfg.plant, cfg).gains["K"])
    np.testing.assert_allclose(got, K, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("theta", [-0.4, 0.4])
def test_pid_places_the_channel_poles_at_s_plus_w_cubed(cfg: Config, theta: float) -> None:
    """Each channel ``b / (s^2 + a_1 s + a_0)`` of eq. (22) with ``K_p + K_i/s + K_d s``:
    the characteristic polynomial ``s (s^2 + a_1 s + a_0) + b (K_d s^2 + K_p s + K_i)``
    is ``(s + w)^3``."""
    gains = pid.design_point(theta, cfg.plant, cfg).gains
    m = loop_model(theta, cfg.plant, cfg.design.pid.u_eq, cfg.design.pid.decouple)
    for ch, name in enumerate(("pitch", "yaw")):
        g = gains[name]
        b, a1, a0 = m.B[2 + ch, ch], -m.A[2 + ch, 2 + ch], -m.A[2 + ch, ch]
        char = np.polyadd(np.polymul([1.0, 0.0], [1.0, a1, a0]),
                          b * np.array([g["Kd"], g["Kp"], g["Ki"]]))
        w = g["w"]
        np.testing.assert_allclose(char, np.poly([-w, -w, -w]), rtol=1e-9, atol=1e-9)


def test_lqri_refuses_weights_of_the_wrong_length(cfg: Config) -> None:
    bad = dataclasses.replace(cfg, design=dataclasses.replace(
        cfg.design, lqri=dataclasses.replace(cfg.design.lqri, q=(1.0,) * 7)))
    with pytest.raises(DesignError, match=r"'design.lqri.q' .* expected 6 state weights"):
        design_bank(bad, method="lqri")


def test_each_kind_has_its_own_design_hash(cfg: Config) -> None:
    hashes = {kind: design_hash(cfg, kind) for kind in KINDS}
    assert len(set(hashes.values())) == len(KINDS)
    # tuning one kind does not redesign another's bank
    tuned = dataclasses.replace(cfg, design=dataclasses.replace(
        cfg.design, pid=dataclasses.replace(cfg.design.pid, yaw_rad_s=5.0)))
    assert design_hash(tuned, "dnrc") == hashes["dnrc"]
    assert design_hash(tuned, "lqri") == hashes["lqri"]
    assert design_hash(tuned, "pid") != hashes["pid"]


@pytest.mark.parametrize("kind", BASELINES)
def test_baseline_bank_files_round_trip_and_are_checked(
    tmp_path: Path, banks: dict[str, Any], kind: str,
) -> None:
    data = dict(banks[kind].data)
    path = save_bank(tmp_path / f"{kind}.json", data)
    loaded = load_bank(path)
    assert loaded.kind == kind and len(loaded.points) == 2
    assert all(p["cross_stable"] == [True, True] for p in data["points"])
    bad = json.loads(path.read_text())
    bad["points"][0]["conditioning_gain"] = [[1.0, 0.0]]
    save_bank(tmp_path / "bad.json", bad)
    with pytest.raises(BankFileError, match=r"points\[0\]\.conditioning_gain is 1x2, expected "
                                            r"4x2"):
        load_bank(tmp_path / "bad.json")
    bad["kind"] = "mpc"
    save_bank(tmp_path / "bad.json", bad)
    with pytest.raises(BankFileError, match="kind is 'mpc', expected one of dnrc, lqri, pid"):
        load_bank(tmp_path / "bad.json")


# ---------------------------------------------------------------------- own feedforward


def _with_kind(cfg: Config, kind: str, **opts: Any) -> Config:
    sec = dataclasses.replace(getattr(cfg.design, kind), **opts)
    return dataclasses.replace(cfg, design=dataclasses.replace(cfg.design, **{kind: sec}))


@pytest.mark.parametrize("kind", BASELINES)
@pytest.mark.parametrize("dnrc", [("reference", "static"), ("design", "none")])
def test_a_baseline_flies_its_own_feedforward_not_the_dnrcs(
    cfg: Config, banks: dict[str, Any], kind: str, dnrc: tuple[str, str],
) -> None:
    """The bank file records the kind's ``[design.KIND] u_eq`` and ``decouple``, and the
    run-time bank flies them whatever ``[bank] u_eq`` and ``decouple`` (the DNRC's) say."""
    own = getattr(cfg.design, kind)
    assert banks[kind]["feedforward"] == {"u_eq": own.u_eq, "decouple": own.decouple}
    bank_cfg = BankConfig(u_eq=dnrc[0], decouple=dnrc[1])
    bank = SwitchedBank.from_data(banks[kind], bank_cfg, T)
    assert (bank.u_eq_mode, bank.decouple) == (own.u_eq, own.decouple)
    assert (bank.decoupler_gain != 0.0) == (own.decouple == "static")
    # the DNRC's bank still flies [bank]'s
    d = SwitchedBank.from_data(banks["dnrc"], bank_cfg, T)
    assert (d.u_eq_mode, d.decouple) == dnrc


def test_the_lqri_carries_no_decoupler_by_default_and_the_pid_does(cfg: Config,
                                                                    banks: dict[str, Any]) -> None:
    """Whatever ``[bank] decouple`` says (default ``static``, the DNRC's), the multivariable
    LQR-I flies without the DNRC's decoupler; its own setting switches it on."""
    assert cfg.bank.decouple == "static"
    assert SwitchedBank.from_data(banks["lqri"], cfg.bank, T).decoupler_gain == 0.0
    on = check_bank_data(design_bank(_with_kind(cfg, "lqri", decouple="static"),
                                     method="lqri"))
    assert SwitchedBank.from_data(on, BankConfig(decouple="none"), T).decoupler_gain == (
        pytest.approx(-cfg.plant.Kyp / cfg.plant.Kyy))


@pytest.mark.parametrize("kind", BASELINES)
def test_baseline_points_are_its_own_and_cover_where_the_profiles_fly(
    cfg: Config, banks: dict[str, Any], kind: str,
) -> None:
    """A baseline's points are ``[design.KIND] theta_eq_deg``, not the DNRC's ``[design]
    theta_eq_deg`` (+-1 rad); by default they span the pitch references of every shipped
    profile, and no wider than their largest."""
    from aero_rt.runtime.profiles import make_profile

    pts = [p["theta_eq_deg"] for p in banks[kind]["points"]]
    assert pts == pytest.approx(list(getattr(cfg.design, kind).theta_eq_deg))
    assert abs(cfg.design.theta_eq_deg[0]) > 57.0  # the premise: the DNRC's are elsewhere
    refs = [math.degrees(make_profile(name).at(t)[0]) for name in ("paper", "steps", "sine")
            for t in np.arange(0.0, 40.0, 0.05)]
    assert min(pts) <= min(refs) and max(pts) >= max(refs)
    assert min(pts) == pytest.approx(min(refs)) and max(pts) == pytest.approx(max(refs))
    moved = design_bank(_with_kind(cfg, kind, theta_eq_deg=(-30.0, 0.0, 30.0)), method=kind)
    assert [p["theta_eq_deg"] for p in moved["points"]] == pytest.approx([-30.0, 0.0, 30.0])


def test_a_baseline_bank_without_its_feedforward_record_is_refused(
    tmp_path: Path, banks: dict[str, Any],
) -> None:
    old = {k: v for k, v in banks["lqri"].data.items() if k != "feedforward"}
    path = save_bank(tmp_path / "old.json", old)
    with pytest.raises(BankFileError, match=r"^bank: this lqri bank has no feedforward "
                                            r"record .*regenerate with `aero-rt design "
                                            r"--method lqri"):
        SwitchedBank.from_file(path, BankConfig(), T)
    bad = {**old, "feedforward": {"u_eq": "sideways", "decouple": "none"}}
    with pytest.raises(BankFileError, match=r"feedforward record .*expected"):
        SwitchedBank.from_data(bad, BankConfig(), T)


def test_the_lqri_tracks_yaw_better_without_the_decoupler(cfg: Config,
                                                          banks: dict[str, Any]) -> None:
    """The LQR-I's cross gains already act on the coupling; the DNRC's static decoupler on
    top of them leaves a larger yaw error at the ends of the levels (paper profile, 30 s,
    the decoupler flown by the bank's own record)."""
    from aero_rt.controllers.baseline import with_feedforward

    ends = {}
    for dec in ("none", "static"):
        data = with_feedforward(banks["lqri"], cfg.design.lqri.u_eq, dec)
        res = simulate(cfg, data, paper_profile(), 30.0)
        assert res.clean, res.reason
        ends[dec] = metrics.summarize(res.records[res.records["t_s"] < 30.0], 30.0)["yaw"]
    print(f"lqri yaw end error {math.degrees(ends['none'].end_error):.2f} deg without the "
          f"decoupler, {math.degrees(ends['static'].end_error):.2f} deg with it")
    assert ends["none"].end_error < ends["static"].end_error
    assert ends["none"].iae < ends["static"].iae


def test_report_varies_the_baselines_own_feedforward(tmp_path: Path, banks: dict[str, Any],
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """``aero-rt report --bank lqri.json`` starts from the bank's own record (measured
    feedforward, no decoupler), not ``[bank]``'s (reference, decoupler), and its decoupler
    variant flies the decoupler: the yaw differs from the configured run."""
    from aero_rt.cli import main

    path = save_bank(tmp_path / "lqri.json", dict(banks["lqri"].data))
    assert main(["report", "--bank", str(path), "--duration", "10", "--json"]) == 0
    fig = json.loads(capsys.readouterr().out)["variants"]
    names = list(fig)
    assert names[0] == "weight, u_eq measured, no decoupler (configured)"
    assert "weight, u_eq reference, no decoupler" in names
    dec = fig["weight, u_eq measured, decoupler"]["axes"]["yaw"]["iae"]
    assert dec != pytest.approx(fig[names[0]]["axes"]["yaw"]["iae"], rel=1e-3)


# ---------------------------------------------------------------------- the bank


@pytest.mark.parametrize("kind", BASELINES)
def test_conditional_integration_holds_the_integrators_while_saturated(
    banks: dict[str, Any], kind: str,
) -> None:
    bank = SwitchedBank.from_data(banks[kind], BankConfig(), T)
    integ = bank.integrators[0]
    assert integ  # every baseline point names its integrators
    y, r = np.array([-1.0, 0.0]), np.array([-0.2, 3.0])  # far off: both motors saturate
    bank.reset(y, r)
    assert bank.i_s == 1
    bank.step(0.0, y, r)
    before = bank.states[0]
    v = bank.step(T, y, r)
    assert np.all(np.abs(v) == 24.0)
    after = bank.states[0]
    for q, _ in integ:
        assert after[q] == before[q]
    # unsaturated, the same integrators integrate the error
    y2 = np.array([0.05, 0.0])  # near level: the PID's K_p (beta - 1) y is small
    r2 = y2 + np.array([0.002, 0.002])
    bank.reset(y2, r2)
    bank.step(0.0, y2, r2)
    a = bank.i_s - 1  # the active controller
    b2 = bank.states[a]
    v2 = bank.step(T, y2, r2)
    assert np.all(np.abs(v2) < 24.0)
    a2 = bank.states[a]
    for q, _ in bank.integrators[a]:
        assert a2[q] == pytest.approx(b2[q] + T * 0.002, rel=1e-9)


# ---------------------------------------------------------------------- closed loop


@pytest.mark.parametrize("kind", BASELINES)
def test_baseline_flies_the_default_scenario(cfg: Config, banks: dict[str, Any],
                                             kind: str) -> None:
    dist = parse_disturbances([DEFAULT_DISTURBANCE])
    res = simulate(cfg, banks[kind], paper_profile(), 60.0, disturbances=dist)
    twin = simulate(cfg, banks[kind], paper_profile(), 60.0)
    assert res.clean, res.reason
    m = metrics.summarize(res.records, 60.0, twin.records)
    print(f"{kind}: pitch IAE {math.degrees(m['pitch'].iae):.1f} deg s, yaw IAE "
          f"{math.degrees(m['yaw'].iae):.1f} deg s, recovery {m['pitch'].recovery_s:.2f} s, "
          f"level ends {math.degrees(m['pitch'].end_error):.2f} deg")
    assert math.degrees(m["pitch"].end_error) <= 1.0
    assert math.isfinite(m["pitch"].recovery_s)


@pytest.mark.parametrize("kind", BASELINES)
def test_baseline_switches_bumplessly(cfg: Config, banks: dict[str, Any], kind: str) -> None:
    """The paper profile crosses theta = 0 at every pitch step: the switching ticks are no
    worse than the run's other ticks, and hard switching is worse: it trips, or its pitch
    tracks worse by half again. (Its steps at the switching ticks can be the smaller: a
    hard-switched baseline's inactive controller runs on the same errors and measurements,
    so its wound-up integrators show over the following second, not on the tick.)"""
    steps, clean, iae = {}, {}, {}
    for bl in (True, False):
        c = _with_bank(cfg, bumpless=bl, hysteresis_deg=0.0 if not bl else 1.0,
                       dwell_s=0.0 if not bl else 0.2)
        res = simulate(c, banks[kind], paper_profile(), 30.0)
        clean[bl] = res.clean
        rec = res.records[: res.run_ticks]
        rec = rec[rec["t_s"] < 30.0]
        steps[bl] = metrics.switch_voltage_steps(rec)
        iae[bl] = metrics.summarize(rec, 30.0)["pitch"].iae
    on, off = steps[True], steps[False]
    print(f"{kind}: bumpless {on.at_switch_v:.2f} V at a switch ({on.elsewhere_v:.2f} V "
          f"elsewhere), pitch IAE {math.degrees(iae[True]):.1f} deg s; hard switching "
          f"{off.at_switch_v:.2f} V, {math.degrees(iae[False]):.1f} deg s"
          f"{'' if clean[False] else ' (tripped)'}")
    assert clean[True] and on.switches >= 5
    assert on.at_switch_v <= 1.5 * on.elsewhere_v
    assert not clean[False] or iae[False] > 1.5 * iae[True]


@pytest.mark.parametrize("kind", BASELINES)
def test_baseline_antiwindup_halves_the_overshoot(cfg: Config, banks: dict[str, Any],
                                                  kind: str) -> None:
    """The report's saturating step (yaw 0 -> 720 deg, pitch held at -30 deg)."""
    over = {}
    for aw in (True, False):
        res = simulate(_with_bank(cfg, antiwindup=aw), banks[kind], antiwindup_profile(), 20.0)
        assert res.clean, res.reason
        rec = res.records[res.records["t_s"] < 20.0]
        assert np.sum(np.abs(rec["v_yaw"]) >= 24.0 - 1e-9) * T > 0.5  # it saturates
        over[aw] = metrics.summarize(rec)["yaw"].overshoot_pct
    print(f"{kind}: 720 deg yaw step overshoot {over[True]:.1f} % with anti-windup, "
          f"{over[False]:.1f} % without")
    assert over[True] <= 0.5 * over[False]


@pytest.mark.parametrize("kind", BASELINES)
def test_baseline_trip_leaves_zero_volts(cfg: Config, banks: dict[str, Any], kind: str) -> None:
    """A nose-down push beyond what the motors hold against gravity (4.5 N m with 2.3 N m
    of gravity at +25 deg, against 4.9 N m at 24 V) drives the pitch past the soft limit:
    the run trips, the tripping tick and the ramp-down are 0 V."""
    from aero_rt.drivers.base import Disturbance

    push = [Disturbance("pitch_torque", -4.5, 1.0, t_s=6.0)]
    res = simulate(cfg, banks[kind], paper_profile(), 15.0, disturbances=push)
    assert not res.clean and "soft limit" in res.reason
    tail = res.records[res.run_ticks - 1:]
    assert np.all(tail["v_pitch"] == 0.0) and np.all(tail["v_yaw"] == 0.0)


def test_run_flies_and_records_a_baseline_bank(tmp_path: Path, banks: dict[str, Any],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """``aero-rt run --bank lqri.json`` flies, records and streams like the DNRC."""
    from aero_rt.cli import main
    from aero_rt.runtime.recorder import read_record

    path = save_bank(tmp_path / "lqri.json", dict(banks["lqri"].data))
    rec_path = tmp_path / "r.csv"
    code = main(["run", "--lockstep", "--bank", str(path), "--duration", "8", "--record",
                 str(rec_path), "--quiet", "--pub", "tcp://127.0.0.1:0", "--control",
                 "tcp://127.0.0.1:0"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "(lqri, 2 points)" in out and "ended cleanly" in out
    rec = read_record(rec_path)
    assert len(rec) > 8 / T and set(np.unique(rec["i_s"])) == {1, 2}


def test_design_command_writes_each_kind(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    from aero_rt.cli import main

    for kind in BASELINES:
        out = tmp_path / f"{kind}.json"
        assert main(["design", "--method", kind, "--out", str(out), "--check-deg", "0"]) == 0
        text = capsys.readouterr().out
        assert f"aero-rt design --method {kind}" in text and "model at 0 deg" in text
        assert load_bank(out).kind == kind
    try:  # an input error: exit code 2, raised by argparse or returned by main
        code: Any = main(["design", "--method", "mpc"])
    except SystemExit as exc:
        code = exc.code
    assert code == 2
