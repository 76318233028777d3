"""Trajectory -> drive cycle: clipping, warm-up ramp, validation and the partial-vehicle rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.config import Workflow
from pipeline.energy.cycle import CycleRules, build_cycle, validate_trace, warmup_ramp

DT = 0.1


def rules(**kw) -> CycleRules:
    base = dict(cv_start_m=500.0, cv_end_m=3150.0, road_length_m=3650.0, dt_s=DT,
                ramp_accel_mps2=1.5, min_duration_s=20.0)
    base.update(kw)
    return CycleRules(**base)


def trace(t0: float = 100.0, x0: float = 4.6, speed: float = 20.0, x_end: float = 3650.0):
    """A constant-speed trace from x0 to x_end starting at t0, sampled every DT."""
    n = int((x_end - x0) / (speed * DT)) + 1
    t = t0 + np.arange(n) * DT
    x = x0 + speed * DT * np.arange(n)
    v = np.full(n, speed, dtype=np.float32)
    return t, x, v


def test_full_traverse_is_clipped_to_the_control_volume_with_a_ramp():
    t, x, v = trace()
    out = build_cycle(t, x, v, rules())
    assert out.ok and out.status == "ok"
    cyc = out.cycle
    # ramp 0 -> 20 m/s at 1.5 m/s^2 is 13.4 s, i.e. ceil(20 / 0.15) = 134 samples
    assert cyc.n_warmup == 134 and math.isclose(cyc.warmup_s, 13.4)
    assert cyc.speed_mps[0] == 0.0 and np.all(np.diff(cyc.speed_mps[:135]) > 0)
    assert np.all(cyc.speed_mps[cyc.n_warmup:] == 20.0)
    # measured part covers the 2650 m control volume (to within one step of travel)
    assert abs(cyc.measured_distance_m - 2650.0) <= 20.0 * DT + 1e-6
    assert np.allclose(np.diff(cyc.time_s), DT)
    first_inside = int(np.argmax(x >= 500.0))
    assert cyc.entry_time_s == pytest.approx(t[first_inside])


def test_ramp_is_empty_from_standstill_and_below_the_first_speed():
    assert len(warmup_ramp(0.0, 1.5, DT)) == 0
    r = warmup_ramp(0.3, 1.5, DT)
    assert list(np.round(r, 9)) == [0.0, 0.15]


@pytest.mark.parametrize("column, value, reason", [
    ("v", np.nan, "NaN in speed_mps"),
    ("x", np.nan, "NaN in position_m"),
    ("t", np.nan, "NaN in time_s"),
    ("v", -0.5, "negative speed"),
])
def test_bad_values_fail_with_a_reason(column, value, reason):
    t, x, v = trace()
    arr = {"t": t, "x": x, "v": v}[column]
    arr[50] = value
    out = build_cycle(t, x, v, rules())
    assert not out.ok and out.cycle is None
    assert out.status.startswith("failed: " + reason)


def test_time_gap_and_non_uniform_step_fail():
    t, x, v = trace()
    gap = t.copy()
    gap[200:] += 1.0
    assert build_cycle(gap, x, v, rules()).status.startswith("failed: time gap of 1.1 s")
    jitter = t.copy()
    jitter[300] += 0.04
    assert build_cycle(jitter, x, v, rules()).status.startswith("failed: non-uniform time step")
    back = t.copy()
    back[300] = back[299]
    assert build_cycle(back, x, v, rules()).status.startswith("failed: time not increasing")


def test_float_rounding_of_times_is_not_a_gap():
    t, x, v = trace(t0=1234.5)
    t = np.array([round(0.1 * k, 10) for k in range(12345, 12345 + len(t))]) + 1e-9
    assert validate_trace(t, x, v.astype(float), DT) is None


def test_too_short_inside_the_control_volume_fails():
    t, x, v = trace(speed=40.0)  # 2650 m at 40 m/s is 66 s
    assert build_cycle(t, x, v, rules(min_duration_s=70.0)).status.startswith("failed: too short")
    assert build_cycle(t, x, v, rules(min_duration_s=60.0)).ok


def test_empty_and_ragged_inputs_fail_without_raising():
    e = np.array([])
    assert build_cycle(e, e, e, rules()).status == "failed: empty trace"
    assert build_cycle(np.zeros(3), np.zeros(2), np.zeros(3), rules()).status.startswith("failed")


def test_partial_traverse_rules():
    t, x, v = trace()
    # recording started with the vehicle already inside the control volume
    s = build_cycle(t[300:], x[300:], v[300:], rules()).status
    assert s == ("excluded: partial traverse "
                 "(already inside the control volume when its trace starts)")
    # still on the road when the trace ends
    s = build_cycle(t[:1000], x[:1000], v[:1000], rules()).status
    assert s == "excluded: partial traverse (still on the road at the end)"
    # never reached the control volume at all
    s = build_cycle(t[:100], x[:100], v[:100], rules()).status
    assert s == "excluded: partial traverse (still on the road at the end)"
    # entered the CV (at t ~ 124.8 s) before the warm-up ended
    s = build_cycle(t, x, v, rules(warmup_end_s=200.0)).status
    assert s == "excluded: partial traverse (entered the control volume before warm-up end)"
    assert build_cycle(t, x, v, rules(warmup_end_s=100.0)).ok
    # entered after the measured window closed
    s = build_cycle(t, x, v, rules(warmup_end_s=0.0, window_end_s=110.0)).status
    assert s == "excluded: partial traverse (entered the control volume after the measured window)"


def test_zero_boundary_accepts_traces_from_the_insertion_point():
    t, x, v = trace(x0=4.6, x_end=3648.0)
    assert build_cycle(t, x, v, rules(cv_start_m=0.0, cv_end_m=3650.0)).ok


def test_rules_from_workflow():
    wf = Workflow()
    r = CycleRules.from_workflow(wf, warmup_end_s=300.0, duration_s=3600.0)
    assert (r.cv_start_m, r.cv_end_m, r.dt_s) == (500.0, 3150.0, 0.1)
    assert (r.warmup_end_s, r.window_end_s) == (300.0, 3900.0)
    r = CycleRules.from_workflow(wf, warmup_end_s=float("nan"))
    assert r.warmup_end_s == -math.inf and r.window_end_s == math.inf
