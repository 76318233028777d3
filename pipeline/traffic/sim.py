"""The libsumo loop: one scenario, one SUMO run, every vehicle recorded at every step.

SUMO moves the humans (W99) and, for the ACC/CACC baselines, the CAVs. MPC CAVs are taken over
the step after SUMO inserts them: their speed mode is set to 0 so SUMO applies the commanded
acceleration exactly instead of silently clamping it to its own safe speed. Any step where the
realised acceleration still differs from the command is counted as a SUMO intervention, and
collisions are detected by SUMO (``--collision.action warn``) and by our own gap check.

Only this module talks to libsumo, and libsumo holds one simulation per process: the stage runs
scenarios in separate processes.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa

from pipeline.config import Workflow
from pipeline.control.base import ControlOutput, Controller, LeaderInfo, VehicleState
from pipeline.schema import TRAJECTORY
from pipeline.traffic import scenario as scn

# How far from the command SUMO's realised acceleration may be before we call it an
# intervention (float32 round-trip and SUMO's own rounding are far below this).
INTERVENTION_TOL_MPS2 = 1e-3


@dataclass
class RunResult:
    """A finished SUMO run: the trajectory table and the raw facts the metrics need."""

    scenario: scn.Scenario
    trajectory: pa.Table
    depart_time_s: dict[str, float]
    arrive_time_s: dict[str, float]
    demand: scn.Demand
    warmup_end_s: float
    end_s: float
    collisions: int
    sumo_interventions: int
    wall_time_s: float
    steps: int
    controller_time_s: float = 0.0


class _Columns:
    """Append-only column buffers; one numpy block per step keeps the loop allocation-light."""

    def __init__(self) -> None:
        self.blocks: dict[str, list] = {n: [] for n in TRAJECTORY.names if n != "scenario_id"}

    def add(self, **cols) -> None:
        for k, v in cols.items():
            self.blocks[k].append(v)

    def table(self, scenario_id: str) -> pa.Table:
        arrays = {}
        for name in TRAJECTORY.names:
            if name == "scenario_id":
                continue
            blocks = self.blocks[name]
            typ = TRAJECTORY.field(name).type
            if blocks and isinstance(blocks[0], np.ndarray):
                arrays[name] = pa.array(np.concatenate(blocks), type=typ)
            else:
                arrays[name] = pa.array([x for b in blocks for x in b], type=typ)
        n = len(arrays["time_s"])
        arrays = {"scenario_id": pa.array([scenario_id] * n, pa.string()), **arrays}
        return pa.Table.from_pydict(arrays, schema=TRAJECTORY)


def _make_controllers(wf: Workflow, sc: scn.Scenario, rng: np.random.Generator):
    """Factory of per-vehicle MPC controllers plus the V2V channel, or (None, None)."""
    if sc.cav_controller != "mpc" or sc.penetration == 0.0:
        return None, None
    from pipeline.config import mpc_settings
    from pipeline.control.comm import PlanChannel
    from pipeline.control.mpc import make_mpc

    settings = mpc_settings(wf)
    channel = PlanChannel(rng, step_s=wf.road.step_s)
    return (lambda vid: make_mpc(settings, vid)), channel


def run_scenario(wf: Workflow, sc: scn.Scenario, work_dir: Path | None = None,
                 controller_factory: Callable[[str], Controller] | None = None,
                 progress: Callable[[float], None] | None = None) -> RunResult:
    """Run one scenario in SUMO (via libsumo) and return its trajectories and raw facts.

    The run lasts until ``duration_s`` after the warm-up end (the first arrival at the exit).
    """
    import libsumo as traci  # imported here: one simulation per process, never at import time

    t_wall = time.perf_counter()
    rng = np.random.default_rng([sc.seed, int(round(sc.flow_vph)), round(sc.penetration * 1000), 7])
    demand = scn.make_demand(wf, sc)
    factory, channel = _make_controllers(wf, sc, rng)
    if controller_factory is not None:
        factory = controller_factory
    tmp = tempfile.TemporaryDirectory(prefix="pipeline-sumo-") if work_dir is None else None
    wdir = Path(tmp.name if tmp else work_dir)
    wdir.mkdir(parents=True, exist_ok=True)
    net = scn.network_path(wf, wdir)
    routes = wdir / f"{sc.scenario_id}.rou.xml"
    routes.write_text(scn.routes_xml(wf, sc, demand))

    dt = wf.road.step_s
    length_veh = wf.vehicle.length_m
    is_cav = dict(zip(demand.vehicle_id, demand.is_cav))
    desired_cav = sc.cav_max_speed_mps
    controllers: dict[str, Controller] = {}
    commanded: dict[str, float] = {}
    depart: dict[str, float] = {}
    arrive: dict[str, float] = {}
    cols = _Columns()
    collisions: set[tuple[str, str, float]] = set()
    interventions = 0
    ctrl_time = 0.0
    driver_of = {v: ("cav" if c else "human") for v, c in is_cav.items()}
    cav_ctrl_name = sc.cav_controller
    warmup_end = np.inf
    horizon = scn.demand_horizon_s(wf) + 3600.0  # hard stop, in case nobody ever arrives
    steps = 0
    # ACC / CACC CAVs enter under the common insertion type, then drive with their own model.
    switch_type = sc.cav_controller in ("acc", "cacc")

    traci.start(scn.sumo_args(net, routes, wf, sc))
    try:
        while True:
            traci.simulationStep()
            steps += 1
            t = round(traci.simulation.getTime(), 6)
            for vid in traci.simulation.getDepartedIDList():
                depart[vid] = t
                if switch_type and is_cav[vid]:
                    traci.vehicle.setType(vid, scn.CAV_OWN_TYPE)
            for vid in traci.simulation.getArrivedIDList():
                arrive[vid] = t
                controllers.pop(vid, None)
                commanded.pop(vid, None)
                if warmup_end == np.inf:
                    warmup_end = t
            for c in traci.simulation.getCollisions():
                collisions.add((c.collider, c.victim, t))
            if t >= warmup_end + wf.study.duration_s or t > horizon:
                break

            ids = traci.lane.getLastStepVehicleIDs(scn.LANE_ID)  # upstream -> downstream
            n = len(ids)
            if n == 0:
                continue
            veh = traci.vehicle
            pos = np.fromiter((veh.getLanePosition(v) for v in ids), float, n)
            spd = np.fromiter((veh.getSpeed(v) for v in ids), float, n)
            acc = np.fromiter((veh.getAcceleration(v) for v in ids), float, n)
            gap = np.full(n, np.nan)
            gap[:-1] = pos[1:] - length_veh - pos[:-1]
            leaders = list(ids[1:]) + [""]
            drivers = [driver_of[v] for v in ids]
            ctrl_names = [cav_ctrl_name if d == "cav" else "w99" for d in drivers]
            qp_status = [""] * n
            qp_us = np.zeros(n, np.float32)
            qp_it = np.zeros(n, np.int32)
            qp_slack = np.zeros(n, bool)
            mode = [""] * n
            intervened = np.zeros(n, bool)
            if np.any(gap < -1e-6):
                for i in np.flatnonzero(gap < -1e-6):
                    collisions.add((ids[i], ids[i + 1], t))

            if factory is not None:
                t_c = time.perf_counter()
                # Downstream first, so each CAV's plan is broadcast before its follower reads
                # the channel; the channel itself delays delivery by one step (METHOD 3.3).
                for i in range(n - 1, -1, -1):
                    vid = ids[i]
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
                    if i + 1 < n:
                        lid = ids[i + 1]
                        lcav = is_cav[lid] and lid in controllers
                        leader = LeaderInfo(
                            vehicle_id=lid, rear_position_m=pos[i + 1] - length_veh,
                            speed_mps=spd[i + 1], accel_mps2=acc[i + 1], length_m=length_veh,
                            is_cav=lcav, plan=channel.latest(lid, t) if (lcav and channel) else None,
                        )
                    out: ControlOutput = ctrl.step(
                        t, VehicleState(pos[i], spd[i], acc[i]), leader, desired_cav)
                    if channel is not None and out.plan is not None:
                        channel.broadcast(t, out.plan)
                    a_cmd = float(out.accel_mps2)
                    # A command that would reverse the car is cut at standstill (SUMO would
                    # clamp it anyway and report an intervention that is not one).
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
                     sumo_intervened=intervened)
            if progress is not None and steps % 600 == 0 and warmup_end < np.inf:
                progress(min(1.0, (t - warmup_end) / wf.study.duration_s))
    finally:
        traci.close()
        if tmp is not None:
            tmp.cleanup()

    return RunResult(
        scenario=sc, trajectory=cols.table(sc.scenario_id), depart_time_s=depart,
        arrive_time_s=arrive, demand=demand,
        warmup_end_s=float(warmup_end) if warmup_end < np.inf else float("nan"),
        end_s=t, collisions=len({(a, b) for a, b, _ in collisions}),
        sumo_interventions=interventions, wall_time_s=time.perf_counter() - t_wall,
        steps=steps, controller_time_s=ctrl_time,
    )
