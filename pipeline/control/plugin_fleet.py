"""The traffic loops' side of a user controller: the MPC fleet interface over one instance per CAV.

The traffic loop (``pipeline.traffic.loop``) calls a fleet with arrays over the CAVs of a step
(see ``pipeline.control.mpc.fleet`` for the contract). ``PluginFleet`` turns each row into the
documented records (``VehicleState``, ``LeaderInfo``) and calls the CAV's own controller
instance. A ``ControlOutput``'s diagnostics are recorded as the MPC's are (``qp_status`` and
``mpc_mode`` must then be values of ``QPStatus`` / ``MPCMode`` or ""); a plain float leaves them
empty, because no MPC made that command.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from pipeline.control.base import ControlOutput, LeaderInfo, VehicleState
from pipeline.control.comm import SlotPlans
from pipeline.control.mpc.fleet import LANE_END_KEY, FleetOutput
from pipeline.control.status import MPCMode, QPStatus
from pipeline.control.plugin import ControllerSpec, load_class
from pipeline.errors import ControllerError


class _Buffers:
    """Per-step output arrays, grown as needed (the loops read them before the next step)."""

    def __init__(self) -> None:
        self.cap = 0

    def views(self, m: int):
        if m > self.cap:
            self.cap = max(m, 2 * self.cap, 64)
            self.accel = np.zeros(self.cap)
            self.status = np.zeros(self.cap, np.int8)
            self.mode = np.zeros(self.cap, np.int8)
            self.iters = np.zeros(self.cap, np.int32)
            self.slack = np.zeros(self.cap, np.bool_)
            self.us = np.zeros(self.cap, np.float32)
        return FleetOutput(self.accel[:m], self.status[:m], self.mode[:m], self.iters[:m],
                           self.slack[:m], self.us[:m])


def _finite(x: Any) -> float | None:
    if isinstance(x, (str, bytes, bool, np.bool_)):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class PluginFleet:
    """The MPC fleet interface (``pipeline.control.mpc.fleet``) over one user controller
    instance per CAV. Plans a controller returns in a ``ControlOutput`` are broadcast to its
    follower over the same V2V channel as the MPC's (one-step delay, ``arrived`` draws)."""

    backend = "plugin"
    keyed = True  # the loops pass each PV's vehicle index, so LeaderInfo names the PV

    def __init__(self, spec: ControllerSpec, vehicle_ids: list[str], is_cav: np.ndarray,
                 length_m: float) -> None:
        self.spec = spec
        self._cls = load_class(spec)
        self._names = list(vehicle_ids)
        self._is_cav = np.asarray(is_cav, bool)
        self._length_m = float(length_m)
        self._ctrl: dict[int, Any] = {}
        self._vid: dict[int, str] = {}
        self._plans = SlotPlans()
        self._buf = _Buffers()

    def _fail(self, what: str, vid: str, time_s: float, exc: BaseException | None = None):
        detail = ""
        if exc is not None:
            first = (str(exc).strip().splitlines() or [""])[0]
            detail = f": {type(exc).__name__}: {first}" if first else f": {type(exc).__name__}"
        return ControllerError(f"controller '{self.spec.name}' ({self.spec.class_ref}) {what} "
                               f"for vehicle {vid} at t = {time_s:.1f} s{detail}")

    def start(self, slot: int, vehicle_id: str) -> None:
        self._vid[slot] = vehicle_id
        try:
            self._ctrl[slot] = self._cls(**self.spec.parameters)
        except Exception as e:  # noqa: BLE001 - user code: one line naming it
            raise self._fail("could not be constructed", vehicle_id, float("nan"), e) from e
        self._plans.clear(slot)

    def stop(self, slot: int) -> None:
        self._ctrl.pop(slot, None)
        self._plans.clear(slot)

    def step(self, time_s: float, slot, position_m, speed_mps, accel_mps2, leader_rear_m,
             leader_speed_mps, leader_accel_mps2, leader_slot, desired_speed_mps,
             arrived, leader_key=None):
        self._plans.deliver()
        m = len(slot)
        out = self._buf.views(m)
        out.status[:] = -1  # "" in qp_status / mpc_mode: no MPC made this command
        out.mode[:] = -1
        out.iterations[:] = 0
        out.slack_active[:] = False
        out.solve_us[:] = 0.0
        for i in range(m):
            k = int(slot[i])
            vid = self._vid[k]
            leader = None
            rear = float(leader_rear_m[i])
            if rear == rear:  # not NaN: a PV within reach
                key = -1 if leader_key is None else int(leader_key[i])
                ls = int(leader_slot[i])
                if key >= 0:
                    lid, cav, length = self._names[key], bool(self._is_cav[key]), self._length_m
                elif key == LANE_END_KEY:
                    lid, cav, length = "", False, 0.0
                else:
                    lid, cav, length = "", ls >= 0, self._length_m
                leader = LeaderInfo(lid, rear, float(leader_speed_mps[i]),
                                    float(leader_accel_mps2[i]), length, cav,
                                    self._plans.latest(ls))
            ego = VehicleState(float(position_m[i]), float(speed_mps[i]), float(accel_mps2[i]))
            t0 = time.perf_counter()
            try:
                res = self._ctrl[k].step(time_s, ego, leader, float(desired_speed_mps[i]))
            except Exception as e:  # noqa: BLE001 - user code: one line naming it
                raise self._fail("raised", vid, time_s, e) from e
            out.solve_us[i] = (time.perf_counter() - t0) * 1e6
            if isinstance(res, ControlOutput):
                a = _finite(res.accel_mps2)
                try:
                    if res.qp_status:
                        out.status[i] = QPStatus(res.qp_status).code
                    if res.mode:
                        out.mode[i] = MPCMode(res.mode).code
                except ValueError as e:
                    raise self._fail("returned a ControlOutput with an unknown qp_status or "
                                     "mode (use QPStatus / MPCMode values or \"\")", vid,
                                     time_s, e) from None
                out.iterations[i] = int(res.qp_iterations)
                out.slack_active[i] = bool(res.slack_active)
                if res.plan is not None and arrived[i]:
                    self._plans.send(k, res.plan)
            else:
                a = _finite(res)
            if a is None:
                raise self._fail(f"returned {res!r} (expected a finite acceleration in m/s^2, "
                                 f"a float or a ControlOutput)", vid, time_s)
            out.accel_mps2[i] = a
        return out
