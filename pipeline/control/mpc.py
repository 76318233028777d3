"""Chance-constrained anticipative / connected MPC of METHOD section 3, solved with OSQP.

One ``MPCController`` drives one CAV. Every 0.1 s simulation step it predicts its preceding
vehicle (PV) over a horizon of N stages of 1 s, solves a QP and returns the first commanded
acceleration, plus its own planned trajectory for its follower (connected mode).

Formulation (all equations refer to ``../shared/METHOD.md``):

* Model (3.1). ``x = [s, v, a]`` with ``x[i+1] = Ad x[i] + Bd u[i]``. The third row of Ad is zero
  and Bd[2] = 1, so ``a[i+1] = u[i]`` exactly: the input is eliminated and the decision variables
  are ``s, v, a`` at stages 1..N (stage 0 is the measured state) plus the slacks. The command of
  stage i is ``u[i] = a[i+1]``.
* Cost (3.2). With u eliminated, ``sum_{i<N}(a[i]^2 + u[i]^2) + a[N]^2 = a[0]^2 + 2 sum_{j=1..N} a[j]^2``;
  ``a[0]`` is measured, hence a constant. Stage-0 gap cost is constant too.
* Constraints (3.4). Powertrain ``u[i] <= b_k + m_k v[i]``, braking ``u[i] >= u_min``, soft speed
  bounds and the chance-constrained gap (3.5), all slacks >= 0 with linear weight q_eps. The
  stage-0 state constraints are dropped: they involve only measured quantities, so they cannot
  change the optimiser.
* Prediction (3.3). Anticipative: constant PV acceleration with speed saturation (integrated
  exactly, see ``predict_constant_accel``). Connected: the PV's broadcast plan, shifted in time by
  its age and re-anchored on the measured PV position; too old -> anticipative.

Numerics (why the per-step cost is small):

* The sparse QP (P, A) is built once per mode and shared; each controller owns one OSQP
  workspace per mode (its own warm start) and per step only ``q, l, u`` change.
* Positions are relative to the ego's current front bumper, and the variables are *deviations*
  from a constant-speed nominal trajectory (``s = v0 t + ds``, ``v = v0 + dv``). The matrices do
  not depend on v0; the shift moves into the vectors as ``l - v0 A e``, ``u - v0 A e`` and
  ``q + v0 P e`` with ``A e``, ``P e`` precomputed. The unknowns are then O(1..10), which is what
  OSQP's absolute tolerance and warm start like.
* Warm start: OSQP's own previous iterate (x, y). In deviation coordinates it is already close
  to the shifted solution; an explicit shift (option "shifted") costs ~8 us of numpy per step and
  saved no iterations (benchmarks/bench_mpc.py ablation: median 51 vs 40 us).
* OSQP derives its cost scaling at setup from the q it is given and keeps it; setting up with
  q = 0 gave a scaling that needed ~170 iterations (p99 8 ms). Set-up with a representative
  gap error (``setup_gap_error_m``) it needs ~15 (median 40 us, p99 135 us, 80 CAVs).
* Two phases (see ``_ModeWorkspace``): a hard QP without slacks first (~25 iterations cold),
  the soft QP with the 1e6 slack weight only when the hard one fails (~1000 iterations).
* check_termination 5 (vs default 25: median 55 us), polishing off (57 us), the compiled solver
  path (public wrapper: 56 us). Numbers from benchmarks/bench_mpc.py, 2-core machine.
* OSQP is called through its compiled solver object (``OSQP._solver``) when available: the public
  ``solve()`` builds a Python namespace of ~20 info fields per call and ``update()`` re-clamps the
  vectors with fresh allocations, which together cost more than the solve at this size.
* Adaptive rho uses a fixed interval (not OSQP's wall-time based default) so that iteration
  counts, and hence the whole traffic simulation, are deterministic.

Robustness (never raise, never collide): see ``MPCController.step``. In short, a solved QP's
command is clipped to the hard acceleration bounds and passed through a kinematic safety check;
on any solver failure the previous plan's command for this instant is reused if it passes the
same check, otherwise a gap-based emergency braking law bounded by u_min is applied.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.stats import norm

from pipeline.control.base import ControlOutput, LeaderInfo, Plan, VehicleState

OSQP_INFTY = 1e30  # OSQP treats |bound| >= 1e30 as infinite; np.inf would be clamped per call

# OSQP status values (osqp.SolverStatus) accepted as a usable solution.
_STATUS_SOLVED = 1
_STATUS_SOLVED_INACCURATE = 2
try:
    from osqp.interface import SolverStatus as _SolverStatus

    _STATUS_NAMES = {s.value: s.name.removeprefix("OSQP_").lower() for s in _SolverStatus}
except ImportError:  # pragma: no cover - older/newer wrapper layouts
    _STATUS_NAMES = {1: "solved", 2: "solved_inaccurate", 7: "max_iter_reached"}
_STATUS_NAMES[-10] = "non_finite"
_STATUS_NAMES[-11] = "forced_failure"  # tests force the failure path


def _require(ok: bool, where: str, message: str) -> None:
    if not ok:
        raise ValueError(f"{where}: {message}")


# Over-speeds up to this are treated as being at v_max (see MPCController.step).
OVERSPEED_TOL_MPS = 0.01


@dataclass(frozen=True, slots=True)
class ModeParameters:
    """One column of the parameter table of METHOD 3.6, plus the PV uncertainty sigma_A (3.5)."""

    horizon_stages: int  # N, stages of ``MPCSettings.stage_dt_s``
    accel_weight: float  # q_a
    gap_weight: float  # q_d
    slack_weight: float  # q_eps
    time_headway_s: float  # T_H
    distance_ref_m: float  # d_r
    distance_min_m: float  # d_m
    # sigma_A: std of the PV's acceleration over the horizon (METHOD 3.5). Chosen (not yet
    # measured), see ANTICIPATIVE / CONNECTED below.
    accel_sigma_mps2: float

    def __post_init__(self) -> None:
        w = "ModeParameters"
        _require(2 <= self.horizon_stages <= 60, w, f"horizon_stages={self.horizon_stages} not in [2, 60]")
        _require(self.accel_weight > 0, w, f"accel_weight={self.accel_weight} must be > 0")
        _require(self.gap_weight > 0, w, f"gap_weight={self.gap_weight} must be > 0")
        _require(self.slack_weight > 0, w, f"slack_weight={self.slack_weight} must be > 0")
        _require(0 <= self.time_headway_s <= 5, w, f"time_headway_s={self.time_headway_s} not in [0, 5]")
        _require(self.distance_ref_m >= 0, w, f"distance_ref_m={self.distance_ref_m} must be >= 0")
        _require(self.distance_min_m >= 0, w, f"distance_min_m={self.distance_min_m} must be >= 0")
        _require(0 <= self.accel_sigma_mps2 <= 5, w, f"accel_sigma_mps2={self.accel_sigma_mps2} not in [0, 5]")


# sigma_A, anticipative: the PV is a human whose future acceleration we extrapolate as constant.
# 0.5 m/s^2 is an engineering choice, NOT yet measured: it sits at the upper end of the
# "acceleration noise" reported for freeway car following (Jones & Potts 1962, Operations
# Research 10(6)), so it is the gentle side for safety; with it the margin peaks at ~4.6 m around
# t = 6.5 s, far below the 1.4 s headway gap, so it binds only in closing manoeuvres. TODO: fit it
# as the std of the constant-acceleration prediction error / (tau^2/2) on recorded human traces.
ANTICIPATIVE = ModeParameters(
    horizon_stages=16,
    accel_weight=2050.0,
    gap_weight=1.0,
    slack_weight=1e6,
    time_headway_s=1.4,
    distance_ref_m=2.0,
    distance_min_m=2.0,
    accel_sigma_mps2=0.5,
)

# sigma_A, connected: the PV's own plan is known; what remains uncertain is how much the PV
# re-plans within the horizon, much less than a human's acceleration. 0.1 m/s^2 is a choice, not
# a measurement (TODO: measure plan-revision error in the string simulator). It keeps the margin
# below 1 m, so the 6 m reference of METHOD 3.6 remains the steady state (with 0.5 the margin
# would exceed d_r - d_m = 4 m at 5-8 s and push the steady gap above d_r).
CONNECTED = ModeParameters(
    horizon_stages=17,
    accel_weight=4000.0,
    gap_weight=1.0,
    slack_weight=1e6,
    time_headway_s=0.0,
    distance_ref_m=6.0,
    distance_min_m=2.0,
    accel_sigma_mps2=0.1,
)


@dataclass(frozen=True, slots=True)
class OSQPOptions:
    """OSQP settings used for every MPC solve (see the benchmark notes for why these values)."""

    eps_abs: float = 1e-3
    eps_rel: float = 1e-4
    max_iter: int = 150  # phase 1 (hard QP); typically converges in ~25
    polishing: bool = False
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 25  # fixed, for determinism (0 = OSQP's timing-based default)
    check_termination: int = 5
    rho: float = 0.1
    sigma: float = 1e-6
    alpha: float = 1.6
    scaling: int = 10
    # Warm start from the shifted previous solution ("shifted"), OSQP's own previous iterate
    # ("previous") or cold ("none").
    warm_start: str = "previous"
    # Phase 2 (soft QP, slacks active) is rare and slow to converge (module doc): more iterations.
    soft_max_iter: int = 4000
    # Representative gap error (m) in the q passed to OSQP's setup, which fixes its cost scaling.
    setup_gap_error_m: float = 100.0
    # Call OSQP's compiled solver object directly (False: only the public wrapper API).
    use_compiled_solver: bool = True
    # A "solved_inaccurate" soft QP is used only if its primal residual (m, m/s) is below this.
    inaccurate_max_residual: float = 0.05

    def __post_init__(self) -> None:
        w = "OSQPOptions"
        _require(0 < self.eps_abs <= 1, w, f"eps_abs={self.eps_abs} not in (0, 1]")
        _require(0 <= self.eps_rel <= 1, w, f"eps_rel={self.eps_rel} not in [0, 1]")
        _require(10 <= self.max_iter <= 100_000, w, f"max_iter={self.max_iter} not in [10, 100000]")
        _require(self.soft_max_iter >= self.max_iter, w, "soft_max_iter must be >= max_iter")
        _require(self.adaptive_rho_interval >= 0, w, "adaptive_rho_interval must be >= 0")
        _require(self.check_termination >= 1, w, "check_termination must be >= 1")
        _require(self.rho > 0 and self.sigma > 0, w, "rho and sigma must be > 0")
        _require(0 < self.alpha < 2, w, f"alpha={self.alpha} not in (0, 2)")
        _require(self.scaling >= 0, w, "scaling must be >= 0")
        _require(self.warm_start in ("shifted", "previous", "none"), w,
                 f"warm_start={self.warm_start!r} not in shifted|previous|none")

    def as_kwargs(self) -> dict:
        """Keyword arguments for ``osqp.OSQP.setup``."""
        return dict(
            eps_abs=self.eps_abs,
            eps_rel=self.eps_rel,
            max_iter=self.max_iter,
            polishing=self.polishing,
            adaptive_rho=self.adaptive_rho,
            adaptive_rho_interval=self.adaptive_rho_interval,
            check_termination=self.check_termination,
            rho=self.rho,
            sigma=self.sigma,
            alpha=self.alpha,
            scaling=self.scaling,
            warm_starting=self.warm_start != "none",
            verbose=False,
        )


@dataclass(frozen=True, slots=True)
class MPCSettings:
    """Everything the MPC needs; validated at construction."""

    anticipative: ModeParameters = ANTICIPATIVE
    connected: ModeParameters = CONNECTED
    stage_dt_s: float = 1.0  # MPC grid (METHOD 3)
    control_dt_s: float = 0.1  # simulation / control period
    # Powertrain limit u <= b_k + m_k v (METHOD 3.4; Ford-Escape-like compact SUV).
    powertrain_slope_1_per_s: tuple[float, float] = (0.285, -0.121)
    powertrain_intercept_mps2: tuple[float, float] = (2.00, 4.83)
    # u_min, the braking limit. -7 m/s^2 (0.71 g) is an emergency stop a passenger car reaches on
    # dry asphalt with margin (full ABS stops of current SUVs are 8.5-10 m/s^2, tyre-road friction
    # ~0.8-0.9 on dry asphalt) while keeping reserve for worn tyres / damp roads. It is a limit,
    # not a target: with q_a = 2050..4000 the MPC only approaches it in emergencies. The SUMO vType
    # of an MPC CAV must allow it (decel / emergencyDecel >= 7).
    accel_min_mps2: float = -7.0
    speed_min_mps: float = 0.0  # v_min, soft (METHOD 3.4)
    # Chance constraint confidence (METHOD 3.5): linear from alpha_start at t = 0 to alpha_end at
    # alpha_ramp_s, constant beyond.
    alpha_start: float = 0.99
    alpha_end: float = 0.50
    alpha_ramp_s: float = 10.0
    # Connected mode: a plan older than this is not trusted -> anticipative mode.
    max_plan_age_s: float = 1.0
    connected_enabled: bool = True
    # Over-speed relief: when the ego is already above v_max, the bound at stage j is
    # max(v_max, v0 - overspeed_decel * t_j), so the linear 1e6 slack does not force u_min braking
    # for a small over-speed (e.g. after v_max is re-tuned); it is recovered at this rate.
    overspeed_decel_mps2: float = 1.0
    # Safety check / emergency law (see MPCController.step): assumed PV braking and margin.
    leader_brake_mps2: float = 7.0
    emergency_margin_m: float = 1.0
    # Standstill hold (see MPCController.step): both stopped and the gap within d_m + extra.
    standstill_speed_mps: float = 0.1
    standstill_gap_extra_m: float = 1.0
    standstill_hold_accel_mps2: float = -1.0
    slack_active_tol: float = 1e-2  # a slack above this (m or m/s) counts as active
    osqp: OSQPOptions = field(default_factory=OSQPOptions)
    # Benchmark reference only: set up a brand-new OSQP problem at every step.
    naive_rebuild: bool = False

    def __post_init__(self) -> None:
        w = "MPCSettings"
        _require(0.1 <= self.stage_dt_s <= 5, w, f"stage_dt_s={self.stage_dt_s} not in [0.1, 5]")
        _require(0 < self.control_dt_s <= self.stage_dt_s, w, "control_dt_s must be in (0, stage_dt_s]")
        _require(len(self.powertrain_slope_1_per_s) == 2 and len(self.powertrain_intercept_mps2) == 2,
                 w, "powertrain_slope_1_per_s and powertrain_intercept_mps2 need 2 entries each")
        _require(all(b > 0 for b in self.powertrain_intercept_mps2), w, "powertrain intercepts must be > 0")
        _require(-12 <= self.accel_min_mps2 <= -1, w, f"accel_min_mps2={self.accel_min_mps2} not in [-12, -1]")
        _require(self.speed_min_mps >= 0, w, "speed_min_mps must be >= 0")
        _require(0.5 <= self.alpha_end <= self.alpha_start < 1, w,
                 f"need 0.5 <= alpha_end <= alpha_start < 1, got {self.alpha_end}, {self.alpha_start}")
        _require(self.alpha_ramp_s > 0, w, "alpha_ramp_s must be > 0")
        _require(0 < self.max_plan_age_s <= 10, w, f"max_plan_age_s={self.max_plan_age_s} not in (0, 10]")
        _require(self.overspeed_decel_mps2 > 0, w, "overspeed_decel_mps2 must be > 0")
        _require(self.leader_brake_mps2 > 0, w, "leader_brake_mps2 must be > 0")
        _require(self.emergency_margin_m >= 0, w, "emergency_margin_m must be >= 0")

    def mode(self, name: str) -> ModeParameters:
        """The parameter column of METHOD 3.6 for ``name`` ("anticipative" | "connected")."""
        return self.connected if name == "connected" else self.anticipative


# ----------------------------------------------------------------------------------------------
# Pieces of METHOD section 3, exposed for the tests


def model_matrices(dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Ad, Bd of METHOD 3.1 for state [s, v, a] and input u (commanded acceleration)."""
    ad = np.array([[1.0, dt_s, dt_s**2 / 4], [0.0, 1.0, dt_s / 2], [0.0, 0.0, 0.0]])
    bd = np.array([dt_s**2 / 4, dt_s / 2, 1.0])
    return ad, bd


def alpha_schedule(times_s: np.ndarray, settings: MPCSettings) -> np.ndarray:
    """Confidence alpha(t) of METHOD 3.5: linear from alpha_start to alpha_end over alpha_ramp_s."""
    frac = np.minimum(np.asarray(times_s, dtype=float) / settings.alpha_ramp_s, 1.0)
    return settings.alpha_start + (settings.alpha_end - settings.alpha_start) * frac


def position_sigma(n_stages: int, dt_s: float, accel_sigma_mps2: float) -> np.ndarray:
    """sigma_s[i], i = 0..n_stages, of METHOD 3.5: sqrt of the (0, 0) entry of A^i Lambda0 A^i'.

    A is the PV's constant-acceleration (double-integrator) transition, Lambda0 = diag(0, 0,
    sigma_A^2). (Equals sigma_A t_i^2 / 2; computed by propagation to follow METHOD literally.)
    """
    a = np.array([[1.0, dt_s, dt_s**2 / 2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    lam = np.diag([0.0, 0.0, accel_sigma_mps2**2])
    out = np.zeros(n_stages + 1)
    ai = np.eye(3)
    for i in range(n_stages + 1):
        out[i] = math.sqrt(max((ai @ lam @ ai.T)[0, 0], 0.0))
        ai = a @ ai
    return out


def chance_margin(params: ModeParameters, settings: MPCSettings) -> np.ndarray:
    """sigma_s[i] Phi^-1(alpha[i]) for i = 0..N: s_alpha = s_r_mean - margin (METHOD 3.5)."""
    n = params.horizon_stages
    t = np.arange(n + 1) * settings.stage_dt_s
    sig = position_sigma(n, settings.stage_dt_s, params.accel_sigma_mps2)
    return sig * norm.ppf(alpha_schedule(t, settings))


def predict_constant_accel(s0_m: float, v0_mps: float, a0_mps2: float, times_s: np.ndarray,
                           v_min_mps: float, v_max_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """Anticipative PV prediction of METHOD 3.3: constant acceleration, speed clipped to [v_min, v_max].

    METHOD writes the recursion ``v[i+1] = clip(v[i] + a dt)``, ``s[i+1] = s[i] + v[i] dt + a dt^2/2``.
    Taken literally the position keeps the acceleration term after the speed saturates (a stopped
    PV would roll backwards), so the position is the exact integral of the clipped speed instead:
    identical to the recursion until saturation, then constant speed. A measured speed outside
    [v_min, v_max] widens the band rather than being clipped.
    """
    lo = min(v_min_mps, v0_mps)
    hi = max(v_max_mps, v0_mps)
    if a0_mps2 > 0.0:
        t_sat = (hi - v0_mps) / a0_mps2
    elif a0_mps2 < 0.0:
        t_sat = (lo - v0_mps) / a0_mps2
    else:
        t_sat = math.inf
    tau = np.minimum(times_s, t_sat)
    v_sat = v0_mps + a0_mps2 * tau
    s = s0_m + v0_mps * tau + 0.5 * a0_mps2 * tau * tau + v_sat * (times_s - tau)
    return s, v_sat


def _braking_floor(s0_m: float, v0_mps: float, brake_mps2: float, times_s: np.ndarray) -> np.ndarray:
    """Position of a vehicle braking at ``brake_mps2`` from (s0, v0) until it stops."""
    v = max(v0_mps, 0.0)
    tau = np.minimum(times_s, v / brake_mps2)
    return s0_m + v * tau - 0.5 * brake_mps2 * tau * tau


def powertrain_max_accel(speed_mps: float, settings: MPCSettings) -> float:
    """Upper acceleration bound min_k(b_k + m_k v) of METHOD 3.4."""
    (m1, m2), (b1, b2) = settings.powertrain_slope_1_per_s, settings.powertrain_intercept_mps2
    return min(b1 + m1 * speed_mps, b2 + m2 * speed_mps)


# ----------------------------------------------------------------------------------------------
# The QP structure, built once per (mode, settings)


class ModeQP:
    """Sparse QP data of one mode: fixed P, A and the per-step vector recipe.

    Variables (stages j = 1..N, block-ordered so per-step updates are contiguous slices):
    ``[s(N), v(N), a(N), eps0(N), eps1(N), eps2(N)]``, as deviations from the constant-speed
    nominal (see module doc). Rows: dynamics of s (N) and v (N) as equalities, powertrain limits
    1 and 2 (N each), braking limit (N), v_min (N), v_max (N), gap (N), slacks >= 0 (3N).
    """

    def __init__(self, params: ModeParameters, settings: MPCSettings) -> None:
        self.params = params
        self.settings = settings
        n = params.horizon_stages
        self.n_stages = n
        dt = settings.stage_dt_s
        self.times_s = np.arange(n + 1) * dt  # stage 0..N
        self.n_var = 6 * n
        self.n_con = 11 * n
        # Variable blocks
        self.iS, self.iV, self.iA = slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n)
        self.iE0, self.iE1, self.iE2 = slice(3 * n, 4 * n), slice(4 * n, 5 * n), slice(5 * n, 6 * n)
        # Row blocks
        self.rDS, self.rDV = slice(0, n), slice(n, 2 * n)
        self.rP1, self.rP2, self.rBR = slice(2 * n, 3 * n), slice(3 * n, 4 * n), slice(4 * n, 5 * n)
        self.rVMIN, self.rVMAX, self.rSAFE = slice(5 * n, 6 * n), slice(6 * n, 7 * n), slice(7 * n, 8 * n)
        self.rSL = slice(8 * n, 11 * n)

        self.P, self.A = self.build_matrices()
        # Nominal direction e: s_j = t_j, v_j = 1 (a, slacks 0); z = v0 e + dz.
        e = np.zeros(self.n_var)
        e[self.iS] = self.times_s[1:]
        e[self.iV] = 1.0
        self.e = e
        self.Ae = self.A @ e
        p_full = self.P + sp.triu(self.P, k=1).T  # P is stored upper-triangular
        self.Pe = p_full @ e

        # Constant parts of the vectors (physical coordinates).
        (m1, m2), (b1, b2) = settings.powertrain_slope_1_per_s, settings.powertrain_intercept_mps2
        self.m1, self.m2, self.b1, self.b2 = m1, m2, b1, b2
        l0 = np.full(self.n_con, -OSQP_INFTY)
        u0 = np.full(self.n_con, OSQP_INFTY)
        l0[self.rDS] = u0[self.rDS] = 0.0
        l0[self.rDV] = u0[self.rDV] = 0.0
        u0[self.rP1] = b1
        u0[self.rP2] = b2
        l0[self.rBR] = settings.accel_min_mps2
        l0[self.rVMIN] = settings.speed_min_mps
        l0[self.rSL] = 0.0
        self.l_base, self.u_base = l0, u0
        q0 = np.zeros(self.n_var)
        q0[3 * n:] = params.slack_weight
        self.q_base = q0
        self.margin_m = chance_margin(params, settings)  # stage 0..N

    def build_matrices(self) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """P (upper triangle) and A of the QP; called once (or every step by the naive variant)."""
        p, s = self.params, self.settings
        n, dt = self.n_stages, s.stage_dt_s
        iS, iV, iA = 0, n, 2 * n
        th, qd, qa = p.time_headway_s, p.gap_weight, p.accel_weight
        j = np.arange(n)
        # Cost (METHOD 3.2) in OSQP's 0.5 z'Pz + q'z form: q_d (s + T_H v - ref)^2 and 2 q_a a^2.
        rows = np.concatenate([iS + j, iV + j, iA + j, iS + j])
        cols = np.concatenate([iS + j, iV + j, iA + j, iV + j])
        vals = np.concatenate([np.full(n, 2 * qd), np.full(n, 2 * qd * th * th), np.full(n, 4 * qa),
                               np.full(n, 2 * qd * th)])
        P = sp.csc_matrix((vals, (rows, cols)), shape=(self.n_var, self.n_var))

        r, c, v = [], [], []

        def add(rr, cc, vv):
            r.append(np.asarray(rr)); c.append(np.asarray(cc)); v.append(np.broadcast_to(vv, np.shape(rr)).astype(float))

        # Dynamics (METHOD 3.1 with u[i] = a[i+1]):
        # s_j - dt^2/4 a_j - s_{j-1} - dt v_{j-1} - dt^2/4 a_{j-1} = 0   (j = 1: rhs from x0)
        # v_j - dt/2 a_j - v_{j-1} - dt/2 a_{j-1} = 0
        rDS, rDV = 0, n
        add(rDS + j, iS + j, 1.0)
        add(rDS + j, iA + j, -dt * dt / 4)
        k = j[1:]
        add(rDS + k, iS + k - 1, -1.0)
        add(rDS + k, iV + k - 1, -dt)
        add(rDS + k, iA + k - 1, -dt * dt / 4)
        add(rDV + j, iV + j, 1.0)
        add(rDV + j, iA + j, -dt / 2)
        add(rDV + k, iV + k - 1, -1.0)
        add(rDV + k, iA + k - 1, -dt / 2)
        # Powertrain (3.4): u_i - m v_i <= b, u_i = a_{i+1}; i = 0 uses the measured v0 (rhs).
        for rP, m in ((2 * n, s.powertrain_slope_1_per_s[0]), (3 * n, s.powertrain_slope_1_per_s[1])):
            add(rP + j, iA + j, 1.0)
            add(rP + k, iV + k - 1, -m)
        add(4 * n + j, iA + j, 1.0)  # braking limit u >= u_min
        add(5 * n + j, iV + j, 1.0)  # v + eps1 >= v_min
        add(5 * n + j, 4 * n + j, 1.0)
        add(6 * n + j, iV + j, 1.0)  # v - eps2 <= v_max
        add(6 * n + j, 5 * n + j, -1.0)
        add(7 * n + j, iS + j, 1.0)  # s - eps0 <= s_alpha - d_m
        add(7 * n + j, 3 * n + j, -1.0)
        add(8 * n + np.arange(3 * n), 3 * n + np.arange(3 * n), 1.0)  # eps >= 0
        A = sp.csc_matrix((np.concatenate(v), (np.concatenate(r), np.concatenate(c))),
                          shape=(self.n_con, self.n_var))
        return P, A


_QP_CACHE: dict[tuple, ModeQP] = {}


def _shared_qp(params: ModeParameters, settings: MPCSettings) -> ModeQP:
    key = (params, settings.stage_dt_s, settings.powertrain_slope_1_per_s,
           settings.powertrain_intercept_mps2, settings.accel_min_mps2, settings.speed_min_mps,
           settings.alpha_start, settings.alpha_end, settings.alpha_ramp_s)
    qp = _QP_CACHE.get(key)
    if qp is None:
        qp = _QP_CACHE[key] = ModeQP(params, settings)
    return qp


class _OSQPHandle:
    """One OSQP problem, called through the compiled solver object when the wrapper exposes it."""

    def __init__(self, P, q, A, l, u, kwargs: dict, compiled: bool = True) -> None:
        self.solver = osqp.OSQP()
        self.solver.setup(P, q, A, l, u, **kwargs)
        # The compiled object skips the wrapper's per-call allocations (see module doc).
        self.fast = getattr(self.solver, "_solver", None) if compiled else None

    def update(self, q: np.ndarray, l: np.ndarray, u: np.ndarray) -> None:
        if self.fast is not None:
            self.fast.update_data_vec(q=q, l=l, u=u)
        else:
            self.solver.update(q=q, l=l, u=u)

    def warm_start(self, x: np.ndarray, y: np.ndarray) -> None:
        if self.fast is not None:
            self.fast.warm_start(x, y)
        else:
            self.solver.warm_start(x=x, y=y)

    def solve(self) -> tuple[int, int, float, np.ndarray, np.ndarray]:
        """(status_val, iterations, primal residual, x, y)."""
        if self.fast is not None:
            self.fast.solve()
            info, sol = self.fast.info, self.fast.solution
            return info.status_val, info.iter, info.prim_res, sol.x, sol.y
        res = self.solver.solve(raise_error=False)
        return res.info.status_val, res.info.iter, res.info.prim_res, res.x, res.y


class _ModeWorkspace:
    """One controller's OSQP problems for one mode, with its buffers and warm-start memory.

    Two phases, same data: the *hard* QP (no slack variables: the soft rows are enforced as hard
    constraints) is tried first, the full *soft* QP of METHOD 3.4 only if the hard one fails.
    Why: the linear slack weight q_eps = 1e6 makes the duals of every inactive slack bound
    equal 1e6, six orders above the rest of the problem, and ADMM then needs ~1000 iterations
    (median 1.6 ms) even when no slack is active. With an exact penalty (q_eps larger than the
    constraint multipliers) the soft QP's minimiser *is* the hard QP's whenever the hard QP is
    feasible, so nothing changes in the controller's behaviour; the hard QP takes ~25
    iterations. The phase-1 duals are checked against q_eps to make sure the penalty is exact.
    The hard problem's rows are the first 8N rows and its variables the first 3N of the soft one,
    so both share the vectors.
    """

    def __init__(self, qp: ModeQP, options: OSQPOptions) -> None:
        self.qp = qp
        self.options = options
        n = qp.n_stages
        self.nh_var, self.nh_con = 3 * n, 8 * n
        self.l = qp.l_base.copy()
        self.u = qp.u_base.copy()
        self.q = qp.q_base.copy()
        self.l_dev = np.empty_like(self.l)
        self.u_dev = np.empty_like(self.u)
        self.q_dev = np.empty_like(self.q)
        self.shift = np.empty_like(self.l)
        self.e_hard = qp.e[: self.nh_var]
        self.hard = self._make_hard()
        self.soft: _OSQPHandle | None = None
        self.has_solution = False
        self.x_prev = np.zeros(qp.n_var)  # last solution in physical (ego-relative) coordinates
        self.y_hard = np.zeros(self.nh_con)
        self.y_soft = np.zeros(qp.n_con)
        self.prev_time_s = -math.inf
        self.prev_pos_m = 0.0

    def _setup_q(self) -> np.ndarray:
        """q used at OSQP setup. OSQP derives its cost scaling from the setup q and keeps it for
        every later update, so it is set up with a representative gap error rather than zeros."""
        q = self.q.copy()
        p = self.qp.params
        q[self.qp.iS] = -2 * p.gap_weight * self.options.setup_gap_error_m
        q[self.qp.iV] = q[self.qp.iS] * p.time_headway_s
        return q

    def _make_hard(self) -> _OSQPHandle:
        qp, nv, nc = self.qp, self.nh_var, self.nh_con
        return _OSQPHandle(qp.P[:nv, :nv], self._setup_q()[:nv], qp.A[:nc, :nv], self.l[:nc], self.u[:nc],
                           self.options.as_kwargs(), self.options.use_compiled_solver)

    def _make_soft(self) -> _OSQPHandle:
        kw = self.options.as_kwargs()
        kw["max_iter"] = self.options.soft_max_iter
        return _OSQPHandle(self.qp.P, self._setup_q(), self.qp.A, self.l, self.u, kw,
                           self.options.use_compiled_solver)

    def rebuild(self) -> None:
        """Naive reference: build the matrices and new OSQP problems from scratch."""
        P, A = self.qp.build_matrices()
        nv, nc = self.nh_var, self.nh_con
        self.hard = _OSQPHandle(P[:nv, :nv], self._setup_q()[:nv], A[:nc, :nv], self.l[:nc], self.u[:nc],
                                self.options.as_kwargs(), self.options.use_compiled_solver)
        self.soft = None
        self.has_solution = False

    def solve(self, v0: float, time_s: float, displacement_m: float,
              force_fail: bool = False) -> tuple[int, int, np.ndarray | None]:
        """Shift to deviation coordinates, warm start, solve. Returns (status, iters, z_phys).

        ``displacement_m`` is how far the ego moved since this workspace's previous solve (its
        positions are relative to the ego's position at that time). ``z_phys`` is None on failure.
        """
        qp = self.qp
        nv, nc = self.nh_var, self.nh_con
        np.multiply(qp.Ae, v0, out=self.shift)
        np.subtract(self.l, self.shift, out=self.l_dev)
        np.subtract(self.u, self.shift, out=self.u_dev)
        np.multiply(qp.Pe, v0, out=self.q_dev)
        self.q_dev += self.q
        warm = self._shifted(v0, time_s, displacement_m)
        hard = self.hard
        hard.update(self.q_dev[:nv], self.l_dev[:nc], self.u_dev[:nc])
        if warm is not None:
            hard.warm_start(warm[:nv], self.y_hard)
        status, iters, _, x, y = hard.solve()
        if force_fail:
            status = -11
        # Only a fully converged hard QP is taken: "solved_inaccurate" here typically means an
        # infeasible hard QP that ran out of iterations before OSQP could certify it.
        if status == _STATUS_SOLVED and np.abs(y[qp.rVMIN.start:]).max() < qp.params.slack_weight:
            z = np.zeros(qp.n_var)
            np.multiply(self.e_hard, v0, out=z[:nv])
            z[:nv] += x
            if np.isfinite(z).all():
                self.x_prev = z
                self.y_hard[:] = y
                self.has_solution = True
                return status, iters, z
        if force_fail:
            return status, iters, None
        # Phase 2: the soft QP of METHOD 3.4 (slacks active or the hard QP infeasible).
        if self.soft is None:
            self.soft = self._make_soft()
        soft = self.soft
        soft.update(self.q_dev, self.l_dev, self.u_dev)
        if warm is not None:
            soft.warm_start(warm, self.y_soft)
        status2, iters2, prim_res, x, y = soft.solve()
        iters += iters2
        if status2 == _STATUS_SOLVED or (status2 == _STATUS_SOLVED_INACCURATE
                                         and prim_res <= self.options.inaccurate_max_residual):
            z = x + v0 * qp.e
            if np.isfinite(z).all():
                self.x_prev = z
                self.y_soft[:] = y
                self.has_solution = True
                return status2, iters, z
            status2 = -10
        return status2, iters, None

    def remember(self, time_s: float, pos_m: float) -> None:
        self.prev_time_s = time_s
        self.prev_pos_m = pos_m

    def _shifted(self, v0: float, time_s: float, displacement_m: float) -> np.ndarray | None:
        """The previous solution moved forward in time by its age, in new deviation coordinates."""
        if self.options.warm_start != "shifted" or not self.has_solution:
            return None
        qp = self.qp
        n = qp.n_stages
        age = time_s - self.prev_time_s
        if not (0.0 < age < qp.settings.stage_dt_s):
            return None
        frac = age / qp.settings.stage_dt_s
        # Interpolate at t + age on the 1 s grid (last stage extrapolated linearly), then
        # re-anchor the positions on the new ego position.
        z = self.x_prev.reshape(6, n)
        nxt = np.empty_like(z)
        nxt[:, :-1] = z[:, 1:]
        nxt[:, -1] = 2 * z[:, -1] - z[:, -2]
        w = (1 - frac) * z + frac * nxt
        w[0] -= displacement_m
        np.maximum(w[3:], 0.0, out=w[3:])
        dz = w.reshape(-1)
        dz -= v0 * qp.e
        return dz


# ----------------------------------------------------------------------------------------------
# The controller


class MPCController:
    """METHOD section 3 MPC for one CAV; implements ``pipeline.control.base.Controller``."""

    def __init__(self, settings: MPCSettings, vehicle_id: str) -> None:
        self.settings = settings
        self.vehicle_id = vehicle_id
        self._ws: dict[str, _ModeWorkspace] = {}
        # Last applied plan: commands on the MPC grid, for the failure fallback.
        self._plan_time_s = -math.inf
        self._plan_u = np.zeros(0)
        self.n_steps = 0
        self._grid_cache: dict[int, np.ndarray] = {}
        # Set the OSQP problems up now (a few hundred us each), not inside a control step.
        self._workspace("anticipative")
        if settings.connected_enabled:
            self._workspace("connected")

    # -- helpers ---------------------------------------------------------------------------

    def _workspace(self, mode: str) -> _ModeWorkspace:
        ws = self._ws.get(mode)
        if ws is None:
            qp = _shared_qp(self.settings.mode(mode), self.settings)
            ws = self._ws[mode] = _ModeWorkspace(qp, self.settings.osqp)
        return ws

    def _connected_prediction(self, qp: ModeQP, time_s: float, ego_pos: float,
                              leader: LeaderInfo) -> np.ndarray:
        """PV rear positions (relative to ego) on our grid from its plan (METHOD 3.3, connected).

        The plan is shifted by its age (interpolated on its grid, extrapolated at its last
        planned speed beyond its horizon) and re-anchored so that stage 0 equals the measured PV
        position: the plan's shape is trusted, the measurement is exact.
        """
        plan = leader.plan
        age = time_s - plan.time_s
        k = (age + qp.times_s) / plan.dt_s
        kmax = len(plan.position_m) - 1
        grid = self._grid_cache.get(kmax)
        if grid is None:
            grid = self._grid_cache[kmax] = np.arange(kmax + 1, dtype=float)
        s = np.interp(k, grid, plan.position_m)
        beyond = k > kmax
        if beyond.any():
            s[beyond] += (k[beyond] - kmax) * plan.dt_s * plan.speed_mps[-1]
        s += (leader.rear_position_m - ego_pos) - s[0]
        return s

    def _safe_command(self, accel: float, ego: VehicleState, leader: LeaderInfo | None) -> float:
        """Largest command <= accel that passes a kinematic worst-case check.

        Check: the ego applies ``accel`` for two control periods (one period of command and one of
        actuation lag, METHOD 3.1's a[k+1] = u[k] at 0.1 s), then brakes at |u_min|, while the PV
        brakes at ``leader_brake_mps2`` from now. If the ego could then not stop behind the PV
        with ``emergency_margin_m`` to spare, the command is replaced by the gap-based emergency
        law: the constant deceleration that stops the ego within the remaining distance, bounded
        by u_min. Returns accel unchanged when safe (or on a free road).
        """
        if leader is None:
            return accel
        s = self.settings
        b_e = -s.accel_min_mps2
        b_r = s.leader_brake_mps2
        gap = leader.rear_position_m - ego.position_m
        v = max(ego.speed_mps, 0.0)
        vr = max(leader.speed_mps, 0.0)
        room = gap - s.emergency_margin_m + vr * vr / (2 * b_r)
        tau = 2 * s.control_dt_s
        v1 = max(v + accel * tau, 0.0)
        d1 = (v + v1) / 2 * tau
        if room - d1 - v1 * v1 / (2 * b_e) >= 0.0:
            return accel
        # Emergency law: decelerate so the stop happens within the room left after the lag.
        avail = room - v * s.control_dt_s
        if avail <= 0.05:
            return s.accel_min_mps2
        return max(s.accel_min_mps2, min(accel, -v * v / (2 * avail)))

    def _fallback_plan(self, time_s: float, ego: VehicleState, accel: float) -> Plan:
        """Broadcast plan for a fallback step: hold ``accel`` (speed saturated at 0)."""
        n = self.settings.anticipative.horizon_stages
        t = np.arange(n + 1) * self.settings.stage_dt_s
        s, v = predict_constant_accel(ego.position_m, ego.speed_mps, accel, t, 0.0, max(ego.speed_mps, 0.0) + 50)
        return Plan(self.vehicle_id, time_s, self.settings.stage_dt_s, s, v)

    # -- the step --------------------------------------------------------------------------

    def step(self, time_s: float, ego: VehicleState, leader: LeaderInfo | None,
             desired_speed_mps: float) -> ControlOutput:
        """One control step (METHOD 3): predict the PV, solve the QP, return u[0].

        Mode: no leader -> "free" (anticipative parameters, a virtual reference running ahead at
        v_max and no gap constraint, so the soft v_max bound and the powertrain limits shape the
        acceleration); a CAV leader with a plan at most ``max_plan_age_s`` old -> "connected";
        otherwise "anticipative".

        Never raises on solver trouble. Status: "solved" / "solved_inaccurate" (QP command used),
        "safety_override" (QP solved but its command failed the kinematic check and was braked),
        "fallback_prev_plan_<why>" (solver failed; previous plan's command for this instant, which
        passed the check), "fallback_emergency_<why>" (solver failed; emergency braking law).
        """
        t0 = time.perf_counter_ns()
        s = self.settings
        self.n_steps += 1
        v0 = float(ego.speed_mps)
        a0 = float(ego.accel_mps2)
        v_max = float(desired_speed_mps)
        if v_max < v0 <= v_max + OVERSPEED_TOL_MPS:
            # A hair above v_max (SUMO's rounding of the desired speed at insertion) is v_max:
            # the over-speed relief QP below needs thousands of OSQP iterations (measured:
            # 4150, i.e. max_iter, for v0 = v_max + 0.0008 m/s); larger over-speeds still take
            # that path and remain slow (a known limit).
            v_max = v0
        if leader is None:
            mode = "free"
        elif (s.connected_enabled and leader.is_cav and leader.plan is not None
              and 0.0 <= time_s - leader.plan.time_s <= s.max_plan_age_s + 1e-9):
            mode = "connected"
        else:
            mode = "anticipative"
        ws = self._workspace("connected" if mode == "connected" else "anticipative")
        qp = ws.qp
        p = qp.params
        n = qp.n_stages
        status_val, iters, z = -10, 0, None
        reason = ""
        if (leader is not None and v0 < s.standstill_speed_mps and leader.speed_mps < s.standstill_speed_mps
                and leader.accel_mps2 <= 0.0
                and leader.rear_position_m - ego.position_m < p.distance_min_m + s.standstill_gap_extra_m):
            # Standstill hold: stopped at (or inside) d_m behind a stopped PV the gap constraint
            # can only be met by reversing, so the hard QP is infeasible and the soft one takes
            # ~1000 iterations to say "stay". Hold the brakes until the PV moves off.
            accel = s.standstill_hold_accel_mps2
            solve_us = (time.perf_counter_ns() - t0) / 1000.0
            return ControlOutput(accel, "standstill_hold", solve_us, 0, False, mode,
                                 self._fallback_plan(time_s, ego, accel))
        try:
            if not (math.isfinite(v0) and math.isfinite(a0) and math.isfinite(ego.position_m)
                    and math.isfinite(v_max)):
                raise FloatingPointError("non-finite input")
            # PV prediction, relative to the ego front bumper.
            if mode == "connected":
                s_r = self._connected_prediction(qp, time_s, ego.position_m, leader)
            elif mode == "anticipative":
                s_r, _ = predict_constant_accel(leader.rear_position_m - ego.position_m,
                                                leader.speed_mps, leader.accel_mps2, qp.times_s,
                                                s.speed_min_mps, max(v_max, leader.speed_mps))
            l, u, q = ws.l, ws.u, ws.q
            dt = s.stage_dt_s
            # Stage-1 dynamics right-hand side from the measured state x0 (3.1).
            l[0] = u[0] = dt * v0 + dt * dt / 4 * a0
            l[n] = u[n] = v0 + dt / 2 * a0
            # Powertrain at stage 0 with the measured speed (3.4).
            u[2 * n] = qp.b1 + qp.m1 * v0
            u[3 * n] = qp.b2 + qp.m2 * v0
            # Soft v_max with over-speed relief.
            if v0 > v_max:
                np.maximum(v0 - s.overspeed_decel_mps2 * qp.times_s[1:], v_max, out=u[qp.rVMAX])
            else:
                u[qp.rVMAX] = v_max
            if mode == "free":
                ref = p.time_headway_s * v0 + v_max * qp.times_s[1:]
                u[qp.rSAFE] = OSQP_INFTY
            else:
                # Chance-constrained gap (3.5): s <= s_alpha - d_m, s_alpha = s_r_mean - margin,
                # but never behind where the PV would be if it braked at leader_brake_mps2 now:
                # the Gaussian of 3.5 ignores that a PV cannot reverse, so behind a stopped PV
                # the margin would demand a backwards move (an infeasible QP at every standstill).
                s_alpha = s_r[1:] - qp.margin_m[1:]
                s_low = _braking_floor(leader.rear_position_m - ego.position_m, leader.speed_mps,
                                       s.leader_brake_mps2, qp.times_s[1:])
                np.minimum(s_low, s_r[1:], out=s_low)
                np.maximum(s_alpha, s_low, out=s_alpha)
                np.subtract(s_alpha, p.distance_min_m, out=u[qp.rSAFE])
                ref = s_r[1:] - p.distance_ref_m
                # Never reference a position beyond free driving at v_max (the free-road
                # reference): a gap target that v_max makes unreachable only presses the
                # solution against the speed bound with huge duals, which took OSQP thousands
                # of iterations in SUMO (platoons cruising at v_max behind a far leader). The
                # cost changes only at stages whose gap target lies beyond what v_max allows.
                np.minimum(ref, p.time_headway_s * v0 + v_max * qp.times_s[1:], out=ref)
            # Gap cost (3.2): linear term of q_d (s + T_H v - ref)^2.
            np.multiply(ref, -2 * p.gap_weight, out=q[qp.iS])
            np.multiply(q[qp.iS], p.time_headway_s, out=q[qp.iV])
            if s.naive_rebuild:
                ws.rebuild()
            status_val, iters, z = ws.solve(v0, time_s, ego.position_m - ws.prev_pos_m)
            ws.remember(time_s, ego.position_m)
        except Exception as exc:  # noqa: BLE001 - a controller must never take the run down
            reason = type(exc).__name__
            z = None
        solve_us = (time.perf_counter_ns() - t0) / 1000.0

        u_hi = powertrain_max_accel(max(v0, 0.0) if math.isfinite(v0) else 0.0, s)
        if z is not None:
            accel = min(max(float(z[2 * n]), s.accel_min_mps2), u_hi)
            status = _STATUS_NAMES.get(status_val, f"status_{status_val}")
            slack_active = bool(z[3 * n:].max() > s.slack_active_tol)
            safe = self._safe_command(accel, ego, leader)
            if safe < accel:
                accel, status = safe, "safety_override"
            self._plan_time_s = time_s
            self._plan_u = z[2 * n:3 * n].copy()
            pos = np.empty(n + 1)
            pos[0] = 0.0
            pos[1:] = z[:n]
            pos += ego.position_m
            spd = np.empty(n + 1)
            spd[0] = v0
            spd[1:] = z[n:2 * n]
            plan = Plan(self.vehicle_id, time_s, s.stage_dt_s, pos, spd)
            return ControlOutput(accel, status, solve_us, int(iters), slack_active, mode, plan)

        # Solver failure: previous plan's command for this instant if still safe, else brake.
        why = reason or _STATUS_NAMES.get(status_val, f"status_{status_val}")
        k = int((time_s - self._plan_time_s) / s.stage_dt_s + 1e-9) if math.isfinite(self._plan_time_s) else -1
        accel = None
        if 0 <= k < len(self._plan_u):
            cand = min(max(float(self._plan_u[k]), s.accel_min_mps2), u_hi)
            if self._safe_command(cand, ego, leader) >= cand:
                accel, status = cand, f"fallback_prev_plan_{why}"
        if accel is None:
            if leader is None:
                accel = min(0.0, u_hi)  # free road: coast, nothing to hit
            else:
                accel = self._safe_command(min(0.0, u_hi), ego, leader)
            status = f"fallback_emergency_{why}"
        if not math.isfinite(accel):
            accel = s.accel_min_mps2
        plan = None
        if math.isfinite(ego.position_m) and math.isfinite(v0):
            plan = self._fallback_plan(time_s, ego, accel)
        return ControlOutput(float(accel), status, solve_us, int(iters), False, mode, plan)


def make_mpc(settings: MPCSettings | None, vehicle_id: str) -> MPCController:
    """Factory used by the traffic loop: one controller per MPC CAV."""
    return MPCController(settings if settings is not None else MPCSettings(), vehicle_id)
