"""One call per simulation step for every MPC CAV: the interface the SUMO loop uses.

The loop (``pipeline.traffic.loop``) gives each MPC CAV a *slot* (a small integer, reused after the
vehicle leaves) and, once per step, arrays over the CAVs present, in the order their plans are
broadcast (downstream first). A fleet backend returns the commands and diagnostics in arrays.
Two backends implement the same contract:

* ``PythonFleet``: one ``MPCController`` per slot (the reference implementation);
* ``pipeline.control.mpc.native.NativeFleet``: the same step in C over the arrays, with OSQP's
  generated solver (``native/``), built on first use.

Per-step inputs (all length m, index i = one CAV):

* ``slot``: the CAV's slot. Its warm start and plans belong to the slot, never to a position in
  the arrays, so the order may change from step to step.
* ``position_m, speed_mps, accel_mps2``: the ego's measured state (front bumper).
* ``leader_rear_m, leader_speed_mps, leader_accel_mps2``: the PV's measured state (rear bumper);
  ``leader_rear_m`` NaN = no PV (free road). The PV may change at any step (lane change, cut-in,
  PV leaving): the prediction always starts from this step's PV state.
* ``leader_slot``: the PV's slot if the PV is an MPC CAV whose broadcasts this ego receives (same
  lane, V2V), else -1 (human PV, or no V2V link). Connected mode reads the last plan *delivered*
  from that slot; a new PV's plan is used as soon as one was delivered from it.
* ``desired_speed_mps``: v_max of each CAV.
* ``leader_key`` (keyword, optional): who each PV is (any stable integer id, e.g. its vehicle
  index; ignored where there is no PV). The leader-change rules (``MPCController.
  _relax_for_new_leader`` and the graded branch of ``_safe_command``) start when the key
  changes to a nearer PV or a PV follows a step without one; both backends keep that state per
  slot. None = every PV the same anonymous one (what the single-lane loop passes).
  ``LANE_END_KEY`` (-2) is the key of a lane end the network loop passes as a stopped
  obstacle.
* ``arrived``: whether this step's broadcast of each CAV reaches its receivers (drawn by the
  caller, docs/method.md section 3.3: each of ``copies`` copies arrives with p = 0.86), visible from the next
  step on (the one-step V2V delay).

Outputs (length m): ``accel_mps2`` (command to apply), ``status`` (``QPStatus.code``), ``mode``
(``MPCMode.code``), ``iterations``, ``slack_active``, ``solve_us``.
"""

from __future__ import annotations

import numpy as np

#: The PV key of a lane end treated as a stopped obstacle (vehicle keys are >= 0, -1: none).
LANE_END_KEY = -2

from pipeline.control.base import LeaderInfo, VehicleState
from pipeline.control.comm import SlotPlans
from pipeline.control.mpc import native
from pipeline.control.mpc.controller import MPCController
from pipeline.control.mpc.fleet_io import Buffers, FleetOutput
from pipeline.control.mpc.settings import MPCSettings
from pipeline.control.status import MPCMode, QPStatus

#: Names the backends are selected by (workflow ``[mpc] backend`` / ``--set mpc.backend=...``).
BACKENDS = ("auto", "native", "python")


class PythonFleet:
    """Reference backend: one ``MPCController`` (own OSQP problems, own warm start) per slot."""

    backend = "python"

    def __init__(self, settings: MPCSettings) -> None:
        self.settings = settings
        self._ctrl: dict[int, MPCController] = {}
        self._plans = SlotPlans()
        self._buf = Buffers()
        self._status_code = {s: s.code for s in QPStatus}
        self._mode_code = {m: m.code for m in MPCMode}

    def start(self, slot: int, vehicle_id: str) -> None:
        """A CAV enters control in ``slot`` (its OSQP problems are set up now)."""
        self._ctrl[slot] = MPCController(self.settings, vehicle_id)
        self._plans.clear(slot)

    def stop(self, slot: int) -> None:
        """The CAV in ``slot`` left: forget its controller and its plans."""
        self._ctrl.pop(slot, None)
        self._plans.clear(slot)

    def step(self, time_s: float, slot, position_m, speed_mps, accel_mps2, leader_rear_m,
             leader_speed_mps, leader_accel_mps2, leader_slot, desired_speed_mps,
             arrived, leader_key=None) -> FleetOutput:
        """Control every CAV of this step; see the module doc for the arrays.

        ``leader_key`` (optional, int per CAV): who the PV is (any stable id, e.g. its vehicle
        index), so the controller sees a leader *change* (cut-in, merge) and applies its
        leader-change rules (``MPCController._relax_for_new_leader``); the multi-lane loop
        passes it. Without it every PV is anonymous and those rules never start."""
        # Plans broadcast last step become visible now (one-step delay).
        self._plans.deliver()
        m = len(slot)
        out = self._buf.views(m)
        for i in range(m):
            k = int(slot[i])
            leader = None
            rear = float(leader_rear_m[i])
            if rear == rear:  # not NaN
                ls = int(leader_slot[i])
                key = "" if leader_key is None else str(int(leader_key[i]))
                leader = LeaderInfo(key, rear, float(leader_speed_mps[i]), float(leader_accel_mps2[i]),
                                    0.0, ls >= 0, self._plans.latest(ls))
            res = self._ctrl[k].step(time_s, VehicleState(float(position_m[i]), float(speed_mps[i]),
                                                          float(accel_mps2[i])),
                                     leader, float(desired_speed_mps[i]))
            if res.plan is not None and arrived[i]:
                self._plans.send(k, res.plan)
            out.accel_mps2[i] = res.accel_mps2
            out.status[i] = self._status_code[res.qp_status]
            out.mode[i] = self._mode_code[res.mode]
            out.iterations[i] = res.qp_iterations
            out.slack_active[i] = res.slack_active
            out.solve_us[i] = res.qp_solve_us
        return out


def make_fleet(settings: MPCSettings, backend: str = "auto"):
    """The fleet controller for ``backend``: "native" (compiled; fails if it cannot be built),
    "python" (reference) or "auto" (native when a C compiler is available, else python).

    Returns ``(fleet, note)``; ``note`` says which backend runs and, for "auto" falling back,
    why (the run records it).
    """
    if backend not in BACKENDS:
        raise ValueError(f"MPC backend {backend!r} not in {', '.join(BACKENDS)}")
    if backend == "python":
        return PythonFleet(settings), "python (requested)"
    if backend == "native":
        return native.NativeFleet(settings), "native (requested)"
    try:
        return native.NativeFleet(settings), "native"
    except native.BuildError as exc:
        return PythonFleet(settings), f"python (native unavailable: {exc})"
