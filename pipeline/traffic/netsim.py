"""The libsumo loop on a user's network: many lanes, lane changes, ramps (``road.network``).

The single-lane study keeps its own loop (``pipeline.traffic.sim``), whose outputs must not
change; this one generalises it. Differences, and why:

* **Position** is the distance travelled along the vehicle's route (SUMO's odometer,
  ``vehicle.getDistance``, plus the front bumper's position at insertion), so ``position_m``
  stays the front bumper's distance from where the route starts, continuous across edges,
  junctions and lane changes: the energy stage integrates it as on the single-lane road.
* **Leader** is SUMO's ``vehicle.getLeader``: the nearest vehicle ahead on the ego's lane and
  its continuation along the route (``gap_m`` is bumper to bumper: getLeader subtracts the ego's
  minGap, which is added back). A leader further than ``lookahead_m`` is no leader: a CAV with
  nothing within its horizon drives to its desired speed (the MPC's "free" mode).
* **Lane changes** are SUMO's (LC2013, strategic / cooperative / speed gain / keep right, the
  default lane-change mode) for humans and CAVs alike; the MPC commands only the longitudinal
  acceleration (speed mode 0, as on the road; the lane-change mode is left at SUMO's default).
  Because speed mode 0 also switches off SUMO's stop at the end of a lane the route must leave
  (an acceleration lane, a lane that does not lead to the off-ramp), a CAV on such a lane sees
  the lane end as a stopped obstacle once it is within comfortable braking distance
  (``LANE_END_DECEL_MPS2``): it brakes only when it has not found a gap in time, as SUMO's own
  drivers do.
* **Changing leaders** (cut-in, a leader that leaves, merging traffic) need nothing special from
  the loop beyond what it hands the controller: the new leader's measured state every step, so
  the prediction starts from it, and a plan only under the connected-mode rule below. How the
  MPC absorbs a too-short gap (slacks, not emergency braking) is the controller's business.
* **Connected mode** only behind a CAV leader on the same lane (getLeader's lane, or the next
  edge of the route) whose plan was made after it last changed lane: a plan made on another
  lane was made for another leader.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.config import Workflow
from pipeline.control.base import ControlOutput, Controller, LeaderInfo, VehicleState
from pipeline.traffic import scenario as scn
from pipeline.traffic.sim import INTERVENTION_TOL_MPS2, RunResult, _Columns, _make_controllers

# A CAV whose lane ends before its route needs it to have changed lane brakes for the lane end
# from the distance at which this deceleration stops it (2-3 m/s^2 is firm but comfortable
# braking; ISO 15622 ACC systems may brake at up to 3.5 m/s^2 on their own).
LANE_END_DECEL_MPS2 = 3.0
LANE_END_MARGIN_M = 20.0


@dataclass
class NetworkRunResult(RunResult):
    """A run on a user's network: the road's facts plus what only a network has."""

    route_length_m: dict[str, float] = field(default_factory=dict)
    # vehicle -> (route edges, cv_start_m, cv_end_m) on its own route (schema.VEHICLES)
    control_volume_m: dict[str, tuple[str, float, float]] = field(default_factory=dict)
    teleports: int = 0
    lane_changes: int = 0


def lookahead_m(wf: Workflow, settings, v_max_mps: float) -> float:
    """How far ahead a leader still matters to the MPC: its longest horizon at the top speed,
    plus the distance reference (beyond that its prediction cannot reach the leader)."""
    stages = max(settings.anticipative.horizon_stages, settings.connected.horizon_stages)
    return stages * settings.stage_dt_s * v_max_mps + settings.anticipative.distance_ref_m + 10.0


def run_network_scenario(wf: Workflow, sc: scn.Scenario, work_dir: Path | None = None,
                         controller_factory: Callable[[str], Controller] | None = None,
                         progress: Callable[[float], None] | None = None) -> NetworkRunResult:
    """Run one scenario on ``wf.road.network`` (via libsumo); see the module docstring."""
    import libsumo as traci  # one simulation per process, never at import time
    from pipeline.config import mpc_settings

    t_wall = time.perf_counter()
    rng = np.random.default_rng([sc.seed, int(round(sc.flow_vph)), round(sc.penetration * 1000), 7])
    demand = scn.make_demand(wf, sc)
    factory, channel = _make_controllers(wf, sc, rng)
    if controller_factory is not None:
        factory = controller_factory
    tmp = tempfile.TemporaryDirectory(prefix="pipeline-sumo-") if work_dir is None else None
    wdir = Path(tmp.name if tmp else work_dir)
    wdir.mkdir(parents=True, exist_ok=True)
    routes = wdir / f"{sc.scenario_id}.rou.xml"
    routes.write_text(scn.routes_xml(wf, sc, demand))
    net, _ = scn._files(wf)
    last_edge_len = {e: info.length_m for e, info in net.edges.items()}

    dt = wf.road.step_s
    settings = mpc_settings(wf)
    cav_factor = sc.cav_max_speed_mps / wf.road.speed_limit_mps
    top_speed = max(i.speed_mps for i in net.edges.values()) * max(
        cav_factor, 1.0 + wf.humans.desired_speed_above_mps / wf.road.speed_limit_mps)
    look_m = lookahead_m(wf, settings, top_speed)
    is_cav = dict(zip(demand.vehicle_id, demand.is_cav))
    driver_of = {v: ("cav" if c else "human") for v, c in is_cav.items()}
    cav_ctrl_name = sc.cav_controller
    controllers: dict[str, Controller] = {}
    commanded: dict[str, float] = {}
    depart: dict[str, float] = {}
    arrive: dict[str, float] = {}
    front0: dict[str, float] = {}  # front bumper's lane position at insertion
    route_len: dict[str, float] = {}
    min_gap: dict[str, float] = {}
    last_lane: dict[str, tuple[str, int]] = {}
    lane_changed_at: dict[str, float] = {}
    lane_end_cache: dict[tuple[str, str], float] = {}  # (route, lane) -> lane end from lane start
    lane_speed: dict[str, float] = {}
    cv: dict[str, tuple[str, float, float]] = {}
    cols = _Columns()
    collisions: set[tuple[str, str, float]] = set()
    interventions = teleports = lane_changes = 0
    ctrl_time = 0.0
    warmup_end = np.inf
    horizon = scn.demand_horizon_s(wf) + 3600.0
    steps = 0
    switch_type = sc.cav_controller in ("acc", "cacc")
    veh = traci.vehicle

    def lane_end(vid: str, lane: str, route_id: str) -> float:
        """Where (from the lane's start) the ego must have left ``lane``; inf if it need not."""
        key = (route_id, lane)
        end = lane_end_cache.get(key)
        if end is None:
            end = np.inf
            for b in veh.getBestLanes(vid):
                if b[0] == lane and b[3] != 0:  # offset != 0: not a lane the route continues on
                    end = float(b[1])
            lane_end_cache[key] = end
        return end

    traci.start(scn.sumo_args(scn.network_path(wf, wdir), routes, wf, sc))
    t = 0.0
    try:
        while True:
            traci.simulationStep()
            steps += 1
            t = round(traci.simulation.getTime(), 6)
            for vid in traci.simulation.getDepartedIDList():
                depart[vid] = t
                x0 = veh.getLanePosition(vid) - veh.getDistance(vid)
                front0[vid] = x0
                route = veh.getRoute(vid)
                route_len[vid] = veh.getLanePosition(vid) + veh.getDrivingDistance(
                    vid, route[-1], last_edge_len[route[-1]])
                min_gap[vid] = veh.getMinGap(vid)
                cv[vid] = (" ".join(route),) + _control_volume(
                    veh, vid, route, route_len[vid], wf, last_edge_len)
                if switch_type and is_cav[vid]:
                    veh.setType(vid, scn.CAV_OWN_TYPE)
            for vid in traci.simulation.getArrivedIDList():
                arrive[vid] = t
                controllers.pop(vid, None)
                commanded.pop(vid, None)
                last_lane.pop(vid, None)
                if channel is not None:
                    channel.forget(vid)
                if warmup_end == np.inf:
                    warmup_end = t
            for c in traci.simulation.getCollisions():
                collisions.add((c.collider, c.victim, t))
            teleports += traci.simulation.getStartingTeleportNumber()
            if t >= warmup_end + wf.study.duration_s or t > horizon:
                break

            ids = veh.getIDList()
            n = len(ids)
            if n == 0:
                continue
            edges = [veh.getRoadID(v) for v in ids]
            lanes = [veh.getLaneID(v) for v in ids]
            lane_idx = np.fromiter((veh.getLaneIndex(v) for v in ids), np.int8, n)
            pos = np.fromiter((veh.getDistance(v) + front0[v] for v in ids), float, n)
            spd = np.fromiter((veh.getSpeed(v) for v in ids), float, n)
            acc = np.fromiter((veh.getAcceleration(v) for v in ids), float, n)
            gap = np.full(n, np.nan)
            leaders = [""] * n
            for i, v in enumerate(ids):
                lead = veh.getLeader(v, look_m)
                if lead and lead[0] and lead[1] + min_gap[v] <= look_m:
                    leaders[i] = lead[0]
                    gap[i] = lead[1] + min_gap[v]
                key = (edges[i], int(lane_idx[i]))
                prev = last_lane.get(v)
                if prev is not None and prev != key and prev[0] == key[0]:
                    lane_changes += 1  # same edge, other lane (an edge change is not one)
                    lane_changed_at[v] = t
                last_lane[v] = key
            if np.any(gap < -1e-6):
                for i in np.flatnonzero(gap < -1e-6):
                    collisions.add((ids[i], leaders[i], t))
            drivers = [driver_of[v] for v in ids]
            ctrl_names = [cav_ctrl_name if d == "cav" else "w99" for d in drivers]
            qp_status = [""] * n
            qp_us = np.zeros(n, np.float32)
            qp_it = np.zeros(n, np.int32)
            qp_slack = np.zeros(n, bool)
            mode = [""] * n
            intervened = np.zeros(n, bool)

            if factory is not None:
                t_c = time.perf_counter()
                row = {v: i for i, v in enumerate(ids)}
                for i, vid in enumerate(ids):
                    if not is_cav[vid]:
                        continue
                    ctrl = controllers.get(vid)
                    if ctrl is None:
                        ctrl = controllers[vid] = factory(vid)
                        veh.setSpeedMode(vid, 0)
                    elif abs(acc[i] - commanded[vid]) > INTERVENTION_TOL_MPS2:
                        intervened[i] = True
                        interventions += 1
                    leader = None
                    lid = leaders[i]
                    if lid:
                        j = row[lid]
                        lcav = is_cav[lid] and lid in controllers
                        same_lane = lanes[j] == lanes[i] or edges[j] != edges[i]
                        plan = channel.latest(lid, t) if (lcav and channel) else None
                        if plan is not None and (not same_lane
                                                 or plan.time_s < lane_changed_at.get(lid, -1.0)):
                            plan = None
                        leader = LeaderInfo(
                            vehicle_id=lid, rear_position_m=pos[i] + gap[i], speed_mps=spd[j],
                            accel_mps2=acc[j], length_m=wf.vehicle.length_m,
                            is_cav=lcav and same_lane, plan=plan)
                    end = lane_end(vid, lanes[i], veh.getRouteID(vid))
                    if end < np.inf:
                        to_end = end - veh.getLanePosition(vid)
                        brake_m = spd[i] ** 2 / (2 * LANE_END_DECEL_MPS2) + LANE_END_MARGIN_M
                        if to_end <= brake_m and (leader is None or to_end < gap[i]):
                            leader = LeaderInfo("", pos[i] + to_end, 0.0, 0.0, 0.0, False)
                    v_des = lane_speed.get(lanes[i])
                    if v_des is None:
                        v_des = lane_speed[lanes[i]] = traci.lane.getMaxSpeed(lanes[i]) * cav_factor
                    out: ControlOutput = ctrl.step(
                        t, VehicleState(pos[i], spd[i], acc[i]), leader, v_des)
                    if channel is not None and out.plan is not None:
                        channel.broadcast(t, out.plan)
                    a_cmd = float(out.accel_mps2)
                    if spd[i] + a_cmd * dt < 0.0:
                        a_cmd = -spd[i] / dt
                    veh.setAcceleration(vid, a_cmd, dt)
                    commanded[vid] = a_cmd
                    qp_status[i] = out.qp_status
                    qp_us[i] = out.qp_solve_us
                    qp_it[i] = out.qp_iterations
                    qp_slack[i] = out.slack_active
                    mode[i] = out.mode
                ctrl_time += time.perf_counter() - t_c

            cols.add(vehicle_id=list(ids), time_s=np.full(n, t), position_m=pos,
                     speed_mps=spd.astype(np.float32), accel_mps2=acc.astype(np.float32),
                     gap_m=gap.astype(np.float32), leader_id=leaders, driver=drivers,
                     controller=ctrl_names, qp_status=qp_status, qp_solve_us=qp_us,
                     qp_iterations=qp_it, qp_slack_active=qp_slack, mpc_mode=mode,
                     sumo_intervened=intervened, edge_id=edges, lane_index=lane_idx)
            if progress is not None and steps % 600 == 0 and warmup_end < np.inf:
                progress(min(1.0, (t - warmup_end) / wf.study.duration_s))
    finally:
        traci.close()
        if tmp is not None:
            tmp.cleanup()

    return NetworkRunResult(
        scenario=sc, trajectory=cols.table(sc.scenario_id), depart_time_s=depart,
        arrive_time_s=arrive, demand=demand,
        warmup_end_s=float(warmup_end) if warmup_end < np.inf else float("nan"),
        end_s=t, collisions=len({(a, b) for a, b, _ in collisions}),
        sumo_interventions=interventions, wall_time_s=time.perf_counter() - t_wall,
        steps=steps, controller_time_s=ctrl_time, route_length_m=route_len,
        control_volume_m=cv, teleports=teleports, lane_changes=lane_changes)


def _control_volume(veh, vid: str, route: tuple[str, ...], route_len_m: float, wf: Workflow,
                    edge_len: dict[str, float]) -> tuple[float, float]:
    """The control volume on this vehicle's route, in its position_m coordinates, exactly (SUMO's
    driving distance, internal junction lanes included): each route minus boundary_m at both
    ends, or from the start of its first measured edge to the end of its last one."""
    if not wf.road.measure_edges:
        return wf.road.boundary_m, route_len_m - wf.road.boundary_m
    on = [k for k, e in enumerate(route) if e in wf.road.measure_edges]
    if not on:
        return float("nan"), float("nan")
    x_now = veh.getLanePosition(vid)
    first, last = route[on[0]], route[on[-1]]
    start = 0.0 if on[0] == 0 else x_now + veh.getDrivingDistance(vid, first, 0.0)
    return start, x_now + veh.getDrivingDistance(vid, last, edge_len[last])
