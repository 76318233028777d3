"""The compiled human step (pipeline/traffic/human): W99 regimes, the delay, collision freedom.

Expected values are computed here from the formulas of docs/calibration.md, not by the code."""

import dataclasses

import numpy as np
import pytest

from pipeline.workflow import load_workflow
from pipeline.traffic.human import HumanDrivers, HumanModel

WF = load_workflow(None)


def _drivers(n, cc1=1.2, vdes=25.0, reaction=0.0, start=0.0, **model):
    m = dataclasses.replace(HumanModel.from_workflow(WF), **model)
    return HumanDrivers(m, np.full(n, cc1), np.full(n, vdes), np.full(n, reaction),
                        np.full(n, start))


def test_free_driving_accelerates_as_w99_and_the_capability_allow():
    d = _drivers(2)
    v = np.array([5.0, 20.0])
    a, regime, guard = d.step(np.arange(2), v, np.full(2, np.nan), np.full(2, np.nan),
                              np.zeros(2), np.full(2, 0.5), np.full(2, 0.25))
    h, veh = WF.humans, WF.vehicle
    v80 = 80 / 3.6
    w99 = h.cc8_mps2 + (h.cc9_mps2 - h.cc8_mps2) * v / v80 + 0.25
    cap = np.minimum(veh.accel_b1 + veh.accel_m1 * v, veh.accel_b2 + veh.accel_m2 * v)
    np.testing.assert_allclose(a, np.minimum(np.minimum(w99, cap), 25.0 - v), rtol=1e-12)
    assert not guard.any()


def test_approaching_a_slower_leader_brakes_as_w99_regime_b():
    # 60 m behind a leader 6 m/s slower: inside SDXv, outside SDXc -> regime B,
    # a = 0.5 dv^2 / (SDXc - dx - 0.1) with SDXc = CC0 + CC1 v_slower, v_slower = vl + dv (u - 0.5)
    d = _drivers(1, cc1=1.2)
    v, vl, dx, u = 20.0, 14.0, 60.0, 0.3
    a, regime, _ = d.step(np.arange(1), np.array([v]), np.array([dx]), np.array([vl]),
                          np.zeros(1), np.array([u]), np.zeros(1))
    dv = vl - v
    sdxc = WF.humans.cc0_m + 1.2 * (vl + dv * (u - 0.5))
    assert regime[0] == 2
    assert a[0] == pytest.approx(0.5 * dv * dv / (sdxc - dx - 0.1), rel=1e-12)


def test_the_driver_sees_the_situation_its_reaction_time_late():
    # Reaction 0.5 s = 5 steps: a leader that appears at a short gap is reacted to 5 steps later
    # (the alert bound off: a huge gap floor is avoided by a leader far faster than us).
    d = _drivers(1, reaction=0.5)
    seen = []
    for step in range(8):
        gap = np.array([np.nan]) if step < 2 else np.array([30.0])
        vl = np.array([np.nan]) if step < 2 else np.array([10.0])
        a, regime, _ = d.step(np.arange(1), np.array([15.0]), gap, vl, np.zeros(1),
                              np.full(1, 0.5), np.zeros(1))
        seen.append(int(regime[0]))
    # free (no leader perceived) until the observation of step 2 is 5 steps old (step 7)
    assert seen[:7] == [0] * 7 and seen[7] != 0


@pytest.mark.parametrize("share, seen_step", [(1.0, 4), (0.5, 9), (0.0, 14)])
def test_the_own_speed_is_seen_its_share_of_the_perception_delay_late(share, seen_step):
    # Free driving (W99's free acceleration depends on the perceived own speed), reaction
    # 1.0 s = 10 steps. The own speed is 2 m/s for steps 0-4, 5 m/s for 5-9, 8 m/s from 10.
    # At step 14 the driver sees its speed of step 14 - round(share * 10): step 4 (2 m/s) at
    # share 1, step 9 (5 m/s) at 0.5, step 14 (8 m/s) at 0.
    d = _drivers(1, vdes=25.0, reaction=1.0, own_speed_delay_share=share)
    speeds = [2.0] * 5 + [5.0] * 5 + [8.0] * 5
    for v in speeds:
        a, regime, _ = d.step(np.arange(1), np.array([v]), np.full(1, np.nan),
                              np.full(1, np.nan), np.zeros(1), np.full(1, 0.5), np.zeros(1))
    h, v80 = WF.humans, 80 / 3.6
    v_seen = speeds[seen_step]
    expected = h.cc8_mps2 + (h.cc9_mps2 - h.cc8_mps2) * v_seen / v80  # u_free = 0
    assert regime[0] == 0
    assert a[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("u", [0.0, 1.0])
@pytest.mark.parametrize("reaction", [0.6, 1.0])
@pytest.mark.parametrize("share", [0.0, 0.5, 1.0])
def test_a_platoon_behind_an_emergency_braking_leader_does_not_collide(u, reaction, share):
    # Worst-case draws (u = 0 / 1 in both random terms), the longest and shortest reaction, the
    # own speed seen at once, half the delay late (the default) or as late as the gap,
    # 20 followers at the shortest desired headway (0.8 s) closing in at +3 m/s, and a leader
    # that brakes at the emergency limit from 30 m/s to a stop. Integrated here (ballistic, as
    # SUMO does) from the returned accelerations: every gap stays above zero.
    n, dt = 21, WF.road.step_s
    emerg = WF.vehicle.emergency_decel_mps2
    d = _drivers(n, cc1=0.8, vdes=33.0, reaction=reaction, start=1.8,
                 own_speed_delay_share=share)
    v = np.full(n, 30.0)
    v[1:] += 3.0
    x = -np.arange(n) * (WF.vehicle.length_m + 0.8 * 30.0)  # front bumpers, leader first
    min_gap = np.inf
    for step in range(600):
        gap = np.r_[np.nan, x[:-1] - WF.vehicle.length_m - x[1:]]
        min_gap = min(min_gap, np.nanmin(gap))
        assert np.nanmin(gap) > 0.0, (step, np.nanargmin(gap))
        vl = np.r_[np.nan, v[:-1]]
        al = np.r_[0.0, a_prev[:-1]] if step else np.zeros(n)
        a, _, _ = d.step(np.arange(n), v, gap, vl, al, np.full(n, u), np.full(n, u))
        a[0] = max(-emerg, -v[0] / dt)  # the leader: emergency braking to a stop
        a_prev = a
        v_new = np.maximum(v + a * dt, 0.0)
        x = x + 0.5 * (v + v_new) * dt
        v = v_new
    assert v[0] == 0.0  # the leader stopped (followers may creep up to their standstill gap)
    # the margin, less what the last step of a stop travels beyond v^2 / (2 B) when the speed
    # is clamped at zero mid-step (at most B dt^2 / 8 = 0.011 m)
    assert min_gap >= WF.humans.guard_margin_m - emerg * dt * dt / 8 - 1e-9
    assert np.all(-a_prev <= emerg + 1e-9)


@pytest.mark.parametrize("reaction", [0.65, 0.85, 1.05])
def test_ordinary_following_is_calm_behind_a_calm_leader(reaction):
    # 15 followers at their desired distance + 2 m behind a leader that drifts +-0.5 m/s
    # (0.3 m/s^2 peak, 20 s period): ordinary following. Measured drivers do this at about
    # the EPA cycles' activity (mean |a| 0.15-0.45 m/s^2 at v >= 10 m/s: HWFET to US06,
    # docs/calibration.md); W99's following regime oscillates at +-CC7 (0.25). Holding the
    # previous acceleration there instead ("hold", w99-demo / SUMO) turns a perception delay
    # into a limit cycle between the regimes: 0.88-0.97 m/s^2 on this platoon.
    n, dt, L = 16, WF.road.step_s, WF.vehicle.length_m
    rng = np.random.default_rng(0)
    cc1 = rng.uniform(1.2, 1.6, n)
    m = HumanModel.from_workflow(WF)
    d = HumanDrivers(m, cc1, np.full(n, 25.0), np.full(n, reaction), np.full(n, 1.2))
    v = np.full(n, 22.0)
    x = -np.r_[0.0, np.cumsum(L + WF.humans.cc0_m + cc1[1:] * 22.0 + 2.0)]
    acc = np.zeros(n)
    activity = []
    for step in range(1800):
        t = step * dt
        gap = np.r_[np.nan, x[:-1] - L - x[1:]]
        assert np.nanmin(gap) > 0.0
        u = rng.random((2, n))
        a, _, _ = d.step(np.arange(n), v, gap, np.r_[np.nan, v[:-1]], np.r_[0.0, acc[:-1]],
                         u[0], u[1])
        a[0] = 0.3 * np.sin(2 * np.pi * t / 20.0)
        acc = a
        v_new = np.maximum(v + a * dt, 0.0)
        x = x + 0.5 * (v + v_new) * dt
        v = v_new
        if t >= 60.0:  # after the first minute
            activity.append(np.abs(a[1:]))
    mean_abs = float(np.mean(activity))
    assert mean_abs < 0.45, mean_abs
    assert v.min() > 18.0  # nobody was brought near a stop by a +-0.5 m/s leader


def test_a_standing_driver_moves_off_its_start_up_delay_after_its_leader_departs():
    # Slow-to-start (start_rule "leader"): both stand, 6 m apart (beyond SDXo = CC0 + CC2, so
    # W99 alone would drive off at once: regime w, free acceleration); the leader moves off at
    # 2 m/s^2 at step 20. Until its leader has been faster than start_speed_mps (1.5) for its
    # start-up delay (1.2 s = 12 steps) the follower stays below stand_speed_mps (1.0: W99 may
    # creep it closer); then it drives off. Expected steps computed here.
    dt = WF.road.step_s
    d = _drivers(1, reaction=0.8, start=1.2, start_rule="leader", stand_speed_mps=1.0,
                 start_speed_mps=1.5)
    v, gap, vl = 0.0, 6.0, 0.0
    first_gone = None
    fast = None
    for step in range(80):
        if step >= 20:
            vl_new = vl + 2.0 * dt
            gap += 0.5 * (vl + vl_new) * dt
            vl = vl_new
        if first_gone is None and vl >= 1.5:
            first_gone = step
        a, _, _ = d.step(np.arange(1), np.array([v]), np.array([gap]), np.array([vl]),
                         np.array([2.0 if step >= 20 else 0.0]), np.full(1, 0.5), np.zeros(1))
        v_new = max(v + a[0] * dt, 0.0)
        if fast is None and v_new > 1.0 + 1e-9:
            fast = step
        gap -= 0.5 * (v + v_new) * dt
        v = v_new
        assert gap > 0.0
    assert first_gone == 20 + int(np.ceil(1.5 / (2.0 * dt) - 1e-9)) - 1
    # released on the 13th step the leader is gone (count > 12), then < 1 m/s to pass 1 m/s
    assert first_gone + 12 <= fast <= first_gone + 12 + 6, (fast, first_gone)
