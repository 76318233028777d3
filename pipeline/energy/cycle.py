"""Trajectory -> drive cycle: clip to the control volume, validate, prepend a warm-up ramp.

A vehicle's trajectory (``schema.TRAJECTORY``, rows every ``road.step_s``) becomes the speed
trace a powertrain model follows. Each vehicle ends with exactly one status, which the energy
stage copies onto every powertrain row of that vehicle, so no vehicle is ever dropped silently:

``ok``
    A :class:`DriveCycle` was built and is evaluated.
``failed: <reason>``
    The trace is unusable; the reason names the defect: ``empty trace``, ``NaN in <column>``,
    ``negative speed``, ``time not increasing``, ``time gap``, ``non-uniform time step`` (all
    checked on the whole trace: a corrupt sample anywhere points to a traffic-stage defect, so
    the vehicle is not trusted at all), or ``too short`` (the part inside the control volume
    lasts less than ``energy.min_duration_s``).
``excluded: partial traverse (<why>)``
    The trace is valid but the vehicle did not traverse the whole control volume inside the
    measured window, so its energy would not be comparable with the others'.

The partial-vehicle rule
------------------------
The control volume (CV) is ``[road.boundary_m, road.length_m - road.boundary_m]`` (METHOD 5).
Each vehicle is evaluated only on the samples inside the CV, and only if it traversed the
*whole* CV within the measured window. Concretely, with the CV entry time being the time of the
first sample at or beyond the CV start:

1. the trace must start before the CV (first position at or below the CV start, or within
   ``ROAD_END_SLACK_M`` of the road entry when the boundary is that small), otherwise
   ``excluded: partial traverse (already inside the control volume when its trace starts)`` —
   e.g. a vehicle already on the road when recording started;
2. the CV entry must be at or after the scenario's warm-up end, otherwise
   ``excluded: partial traverse (entered the control volume before warm-up end)``;
3. the CV entry must be before the end of the measured window (warm-up end + duration), when
   the trajectories run longer, otherwise ``excluded: partial traverse (entered the control
   volume after the measured window)``;
4. the trace must reach the CV end, otherwise ``excluded: partial traverse (still on the road
   at the end)``.

Vehicles are thus counted by the window in which they *enter* the CV, a standard choice for
travel-time and energy measures over a section: every counted vehicle has the same path, and
none is counted twice across windows.

The warm-up ramp
----------------
A forward-looking powertrain model starts from standstill; a cycle that starts at 25 m/s would
begin with an impossible step. The cycle is therefore preceded by a ramp from 0 at
``energy.ramp_accel_mps2`` up to (not including) the first CV speed; its length ``warmup_s`` is
passed to the runner, which excludes it from the energy figures (METHOD 6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# SUMO inserts a vehicle with its front bumper at about its own length past the road entry and
# removes it once the front bumper passes the exit, so a trace that begins within this distance
# of the entry (ends within it of the exit) counts as observed from the entry (to the exit).
ROAD_END_SLACK_M = 10.0

# Relative tolerance on the time step: times are float multiples of the step, so they carry
# rounding error, but any real gap or irregular step is a whole fraction of a step.
_DT_REL_TOL = 1e-3

STATUS_OK = "ok"


@dataclass(frozen=True)
class CycleRules:
    """Everything needed to turn one scenario's trajectories into drive cycles."""

    cv_start_m: float
    cv_end_m: float
    road_length_m: float
    dt_s: float
    ramp_accel_mps2: float
    min_duration_s: float
    warmup_end_s: float = -math.inf  # unknown warm-up: rule 2 is off
    window_end_s: float = math.inf  # unknown window end: rule 3 is off
    # Traces from elsewhere (pipeline.energy.sources): not on our road, evaluated whole
    # (no control-volume clipping, no partial-traverse rule); ramp and checks as usual.
    whole_trace: bool = False

    @classmethod
    def from_workflow(cls, wf, warmup_end_s: float | None = None,
                      duration_s: float | None = None) -> "CycleRules":
        """Rules from a :class:`pipeline.config.Workflow` and the scenario's measured window."""
        warm = -math.inf if warmup_end_s is None or not math.isfinite(warmup_end_s) \
            else float(warmup_end_s)
        end = math.inf
        if math.isfinite(warm) and duration_s is not None and math.isfinite(duration_s):
            end = warm + float(duration_s)
        return cls(
            cv_start_m=wf.road.boundary_m,
            cv_end_m=wf.road.length_m - wf.road.boundary_m,
            road_length_m=wf.road.length_m,
            dt_s=wf.road.step_s,
            ramp_accel_mps2=wf.energy.ramp_accel_mps2,
            min_duration_s=wf.energy.min_duration_s,
            warmup_end_s=warm,
            window_end_s=end,
        )


@dataclass(frozen=True)
class DriveCycle:
    """A uniformly sampled speed trace, warm-up ramp first.

    ``time_s`` starts at 0 and steps by ``dt_s``; the first ``warmup_s`` seconds are the ramp
    from standstill and are not part of the measured cycle. ``entry_time_s`` is the simulation
    time of the first measured sample (the vehicle's CV entry).
    """

    time_s: np.ndarray
    speed_mps: np.ndarray
    dt_s: float
    warmup_s: float
    entry_time_s: float

    @property
    def n_warmup(self) -> int:
        return int(round(self.warmup_s / self.dt_s))

    @property
    def measured_duration_s(self) -> float:
        return (len(self.speed_mps) - self.n_warmup) * self.dt_s

    @property
    def measured_distance_m(self) -> float:
        """Distance of the measured part by the rectangle rule (the runner integrates its own)."""
        return float(self.speed_mps[self.n_warmup:].sum() * self.dt_s)


@dataclass(frozen=True)
class CycleOutcome:
    """The result of :func:`build_cycle`: a cycle when ``status == "ok"``, else the reason."""

    status: str
    cycle: DriveCycle | None = None

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK


def _failed(reason: str) -> CycleOutcome:
    return CycleOutcome(f"failed: {reason}")


def _excluded(why: str) -> CycleOutcome:
    return CycleOutcome(f"excluded: partial traverse ({why})")


def validate_trace(time_s: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                   dt_s: float) -> str | None:
    """The reason a raw trace is unusable, or ``None`` when it is sound. Never raises."""
    if len(time_s) == 0:
        return "empty trace"
    for name, arr in (("time_s", time_s), ("position_m", position_m), ("speed_mps", speed_mps)):
        bad = ~np.isfinite(arr)
        if bad.any():
            return f"NaN in {name} ({int(bad.sum())} of {len(arr)} samples)"
    neg = speed_mps < 0
    if neg.any():
        i = int(np.argmax(neg))
        return f"negative speed ({speed_mps[i]:.3g} m/s at t={time_s[i]:.1f} s)"
    if len(time_s) > 1:
        step = np.diff(time_s)
        tol = _DT_REL_TOL * dt_s
        if (step <= 0).any():
            i = int(np.argmax(step <= 0))
            return f"time not increasing at t={time_s[i]:.1f} s"
        off = np.abs(step - dt_s) > tol
        if off.any():
            i = int(np.argmax(off))
            # A whole number of missing steps is a gap (dropped samples); anything else means
            # the trace is not on the simulation's time grid.
            k = step[i] / dt_s
            if k > 1.5 and abs(k - round(k)) * dt_s <= tol:
                return f"time gap of {step[i]:.3g} s at t={time_s[i]:.1f} s"
            return (f"non-uniform time step ({step[i]:.3g} s, expected {dt_s:g} s) "
                    f"at t={time_s[i]:.1f} s")
    return None


def warmup_ramp(first_speed_mps: float, accel_mps2: float, dt_s: float) -> np.ndarray:
    """Speeds 0, a dt, 2 a dt, ... strictly below ``first_speed_mps`` (empty when it is 0)."""
    n = int(math.ceil(first_speed_mps / (accel_mps2 * dt_s) - 1e-9))
    return np.arange(max(n, 0), dtype=np.float64) * (accel_mps2 * dt_s)


def build_cycle(time_s: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                rules: CycleRules) -> CycleOutcome:
    """Turn one vehicle's trace (time-ordered) into a :class:`DriveCycle`, or say why not.

    Applies the validation and the partial-vehicle rule of this module's docstring. Never
    raises on bad data: every problem becomes the outcome's status.
    """
    t = np.asarray(time_s, dtype=np.float64)
    x = np.asarray(position_m, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    if not (len(t) == len(x) == len(v)):
        return _failed("columns of different length")
    reason = validate_trace(t, x, v, rules.dt_s)
    if reason:
        return _failed(reason)
    if rules.whole_trace:
        return _whole_trace_cycle(t, v, rules)

    if x[0] > max(rules.cv_start_m, ROAD_END_SLACK_M):
        return _excluded("already inside the control volume when its trace starts")
    inside = (x >= rules.cv_start_m) & (x <= rules.cv_end_m)
    if not inside.any():
        # Never reached the CV start, or jumped over the whole CV between two samples (only
        # possible with a CV shorter than one step's travel): either way not a full traverse.
        return _excluded("still on the road at the end")
    i0 = int(np.argmax(inside))
    entry_time_s = float(t[i0])
    # Half a step of tolerance: warm-up end and sample times are both on the step grid.
    if entry_time_s < rules.warmup_end_s - 0.5 * rules.dt_s:
        return _excluded("entered the control volume before warm-up end")
    if entry_time_s >= rules.window_end_s - 0.5 * rules.dt_s:
        return _excluded("entered the control volume after the measured window")
    if x[-1] < min(rules.cv_end_m, rules.road_length_m - ROAD_END_SLACK_M):
        return _excluded("still on the road at the end")
    # Positions only grow (speed >= 0 was checked), so the inside samples are contiguous.
    i1 = len(x) - int(np.argmax(inside[::-1]))
    measured = v[i0:i1]
    duration_s = len(measured) * rules.dt_s
    if duration_s < rules.min_duration_s:
        return _failed(f"too short ({duration_s:.1f} s < {rules.min_duration_s:g} s "
                       f"inside the control volume)")

    ramp = warmup_ramp(float(measured[0]), rules.ramp_accel_mps2, rules.dt_s)
    speed = np.concatenate([ramp, measured])
    cycle = DriveCycle(
        time_s=np.arange(len(speed), dtype=np.float64) * rules.dt_s,
        speed_mps=speed,
        dt_s=rules.dt_s,
        warmup_s=len(ramp) * rules.dt_s,
        entry_time_s=entry_time_s,
    )
    return CycleOutcome(STATUS_OK, cycle)


def _whole_trace_cycle(t: np.ndarray, v: np.ndarray, rules: CycleRules) -> CycleOutcome:
    """The cycle of a whole external trace: the ramp, then every sample."""
    duration_s = len(v) * rules.dt_s
    if duration_s < rules.min_duration_s:
        return _failed(f"too short ({duration_s:.1f} s < {rules.min_duration_s:g} s)")
    ramp = warmup_ramp(float(v[0]), rules.ramp_accel_mps2, rules.dt_s)
    speed = np.concatenate([ramp, v])
    return CycleOutcome(STATUS_OK, DriveCycle(
        time_s=np.arange(len(speed), dtype=np.float64) * rules.dt_s, speed_mps=speed,
        dt_s=rules.dt_s, warmup_s=len(ramp) * rules.dt_s, entry_time_s=float(t[0])))
