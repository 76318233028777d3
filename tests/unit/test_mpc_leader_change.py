"""The MPC when its leader changes: a cut-in, a leader that leaves, no leader at all."""

import dataclasses
import math

import pytest

from pipeline.control.base import LeaderInfo, VehicleState
from pipeline.control.mpc import MPCSettings, make_mpc

V_MPS = 25.0


def _two_steps(settings, first: LeaderInfo | None, second: LeaderInfo | None):
    """Step once behind ``first``, then 0.1 s later (ego 2.5 m on) behind ``second``."""
    c = make_mpc(settings, "ego")
    out1 = c.step(0.0, VehicleState(0.0, V_MPS, 0.0), first, V_MPS)
    return c.step(0.1, VehicleState(2.5, V_MPS, out1.accel_mps2), second, V_MPS)


def _hand_graded(gap_m, v, vr, s):
    """Largest command that passes the kinematic check (hand algebra, see controller)."""
    room = gap_m - s.emergency_margin_m + vr * vr / (2 * s.leader_brake_mps2)
    tau, b = 2 * s.control_dt_s, -s.accel_min_mps2
    w = b * (-tau / 2 + math.sqrt(tau * tau / 4 + 2 * (room - v * tau / 2) / b))
    return (w - v) / tau


def test_close_cut_in_brakes_as_much_as_needed_not_emergency():
    s = MPCSettings()
    far = LeaderInfo("far", 45.0, V_MPS, 0.0, 4.6, False)
    cut = LeaderInfo("cut", 2.5 + 8.0, 24.0, 0.0, 4.6, False)  # 8 m gap, 1 m/s slower
    out = _two_steps(s, far, cut)
    # 8 m at 25 vs 24 m/s: the worst case (PV brakes at 7 m/s^2 now) needs
    # -2.06 m/s^2 by hand; the emergency law would have braked at -6.85.
    assert out.accel_mps2 == pytest.approx(_hand_graded(8.0, V_MPS, 24.0, s), abs=0.01)
    assert out.accel_mps2 == pytest.approx(-2.06, abs=0.02)
    off = _two_steps(dataclasses.replace(s, cut_in_decel_mps2=0.0), far, cut)
    room = 8.0 - s.emergency_margin_m + 24.0 ** 2 / (2 * s.leader_brake_mps2)
    assert off.accel_mps2 == pytest.approx(-V_MPS ** 2 / (2 * (room - V_MPS * 0.1)), abs=0.01)


def test_cut_in_inside_the_chance_constraint_is_met_by_firm_braking():
    # 12 m at 22 vs 25 m/s: the chance constraint is out of reach, and with its 1e6 slack
    # weight the QP alone would brake at u_min; relaxed, the ego brakes no harder than the
    # hand-computed kinematic need (and the prediction starts from the new PV).
    s = MPCSettings()
    far = LeaderInfo("far", 45.0, V_MPS, 0.0, 4.6, False)
    cut = LeaderInfo("cut", 2.5 + 12.0, 22.0, 0.0, 4.6, False)
    out = _two_steps(s, far, cut)
    need = _hand_graded(12.0, V_MPS, 22.0, s)
    assert out.accel_mps2 >= min(need, -s.cut_in_decel_mps2) - 0.05
    assert out.accel_mps2 > s.accel_min_mps2 + 1.0
    off = _two_steps(dataclasses.replace(s, cut_in_decel_mps2=0.0), far, cut)
    assert off.accel_mps2 <= s.accel_min_mps2 + 0.5


def test_leader_that_leaves_changes_nothing_but_the_leader():
    # The PV exits and the next one, farther ahead, becomes the PV: no relief episode, so the
    # command is the same as with the rule switched off.
    s = MPCSettings()
    near = LeaderInfo("near", 30.0, V_MPS, 0.0, 4.6, False)
    next_ = LeaderInfo("next", 2.5 + 60.0, 23.0, -0.5, 4.6, False)
    on = _two_steps(s, near, next_)
    off = _two_steps(dataclasses.replace(s, cut_in_decel_mps2=0.0), near, next_)
    assert on.accel_mps2 == off.accel_mps2
    assert on.qp_status == "solved"


def test_no_leader_drives_to_desired_speed():
    c = make_mpc(MPCSettings(), "ego")
    out = c.step(0.0, VehicleState(0.0, 15.0, 0.0), None, V_MPS)
    assert out.mode == "free" and out.accel_mps2 > 0.5
