"""Tests of aero_rt.controllers.scheduling: eq. (13)/(29), hysteresis band, dwell time."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from aero_rt.controllers.scheduling import Scheduler, region_boundaries, region_of, select_index
from hypothesis import given, settings
from hypothesis import strategies as st

PAPER_POINTS = (-1.0, 1.0)  # +-1 rad, the points behind Table 2 (paper-notes)


def test_paper_points_give_the_boundary_of_eq_29() -> None:
    assert region_boundaries(PAPER_POINTS).tolist() == [0.0]


@pytest.mark.parametrize(
    ("theta_deg", "expected"),
    [(-60.0, 1), (-30.0, 1), (-1e-9, 1), (0.0, 1), (1e-9, 2), (30.0, 2), (60.0, 2),
     (-90.0, 1), (90.0, 2)],
)
def test_region_of_follows_eq_29(theta_deg: float, expected: int) -> None:
    # eq. (29): I_s = 1 for -60 <= theta <= 0 deg, I_s = 2 for 0 < theta <= 60 deg; outside
    # the domain the outer controllers are kept (eq. 13's first and last regions)
    b = region_boundaries(PAPER_POINTS)
    assert region_of(math.radians(theta_deg), b) == expected


def test_region_of_with_l_points_uses_midpoints() -> None:
    pts = np.radians([-50.0, -20.0, 10.0, 50.0])
    b = region_boundaries(pts)
    np.testing.assert_allclose(np.degrees(b), [-35.0, -5.0, 30.0])
    got = [region_of(math.radians(t), b) for t in (-60, -36, -35, -34, -6, -4, 29, 31, 60)]
    assert got == [1, 1, 1, 2, 2, 3, 3, 4, 4]


def test_single_point_is_always_one() -> None:
    b = region_boundaries([0.3])
    assert b.size == 0
    assert region_of(-1.0, b) == region_of(1.0, b) == 1


@pytest.mark.parametrize(
    ("points", "match"),
    [((), "at least one"), ((1.0, 1.0), "strictly increasing"), ((1.0, -1.0), "strictly"),
     ((0.0, math.nan), "finite")],
)
def test_bad_points_are_refused(points: tuple[float, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        region_boundaries(points)


@pytest.mark.parametrize(("hyst", "dwell", "match"),
                         [(-0.1, 0.2, "hysteresis"), (math.inf, 0.2, "hysteresis"),
                          (0.01, -1.0, "dwell_s"), (0.01, math.nan, "dwell_s")])
def test_bad_options_are_refused(hyst: float, dwell: float, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Scheduler(PAPER_POINTS, hyst, dwell)


def test_hysteresis_band_keeps_the_active_controller() -> None:
    b = region_boundaries(PAPER_POINTS)
    h = math.radians(1.0)
    # from region 1, crossing 0 by less than the band keeps I_s = 1
    assert select_index(1, math.radians(0.9), b, h) == 1
    assert select_index(1, math.radians(1.1), b, h) == 2
    # from region 2, going below 0 by less than the band keeps I_s = 2
    assert select_index(2, math.radians(-0.9), b, h) == 2
    assert select_index(2, math.radians(-1.1), b, h) == 1
    # without a band it is eq. (29) exactly
    assert select_index(1, 1e-9, b, 0.0) == 2
    assert select_index(2, 0.0, b, 0.0) == 1


def test_dwell_blocks_a_second_switch() -> None:
    s = Scheduler(PAPER_POINTS, 0.0, dwell_s=0.2)
    assert s.reset(-0.5) == 1
    assert s.update(0.00, 0.1) is True and s.i_s == 2
    assert s.update(0.10, -0.1) is False and s.i_s == 2  # 0.1 s < dwell
    assert s.update(0.19, -0.1) is False
    assert s.update(0.20, -0.1) is True and s.i_s == 1
    assert s.switch_count == 2


def test_reset_ignores_hysteresis_and_nan_keeps_controller() -> None:
    s = Scheduler(PAPER_POINTS, math.radians(5.0), dwell_s=1.0)
    assert s.reset(math.radians(0.5)) == 2  # no band at start: eq. (29) alone
    assert s.update(0.0, math.nan) is False and s.i_s == 2
    assert s.reset(math.nan) == 1


thetas = st.lists(st.floats(-1.2, 1.2), min_size=1, max_size=300)


@settings(max_examples=200, deadline=None)
@given(thetas)
def test_without_band_and_dwell_it_is_eq_13(seq: list[float]) -> None:
    s = Scheduler(PAPER_POINTS, 0.0, 0.0)
    s.reset(seq[0])
    for k, th in enumerate(seq):
        s.update(0.02 * k, th)
        assert s.i_s == region_of(th, s.boundaries)


@settings(max_examples=200, deadline=None)
@given(thetas, st.floats(0.0, 0.05),
       st.one_of(st.just(0.0), st.floats(0.01, 1.0)))
def test_switches_respect_band_and_dwell(seq: list[float], hyst: float, dwell: float) -> None:
    pts = (-1.0, 0.0, 1.0)
    s = Scheduler(pts, hyst, dwell)
    s.reset(seq[0])
    times = []
    for k, th in enumerate(seq):
        before = s.i_s
        t = 0.02 * k
        if s.update(t, th):
            times.append(t)
            # the pitch left the old region by more than the band, and the new region
            # contains it (eq. 13)
            assert s.i_s == region_of(th, s.boundaries)
            lo = s.boundaries[before - 2] - hyst if before >= 2 else -math.inf
            hi = s.boundaries[before - 1] + hyst if before <= len(s.boundaries) else math.inf
            assert not (lo < th <= hi)
    assert s.switch_count == len(times)
    assert all(b - a >= dwell - 1e-12 for a, b in itertools.pairwise(times))
    span = 0.02 * (len(seq) - 1)
    assert len(times) <= (math.floor(span / dwell) + 1 if dwell > 0 else len(seq))
