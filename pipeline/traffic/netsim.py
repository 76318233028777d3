"""A user's network as a road of the traffic loop: many lanes, lane changes, ramps
(``road.network``).

The loop (``pipeline.traffic.loop``) is the single-lane road's (``pipeline.traffic.sim``), whose
outputs must not change; this road generalises that one. Differences, and why:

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
  acceleration (speed mode 0, as on the road). Because it does, CAVs never get LC2013's
  lane-change speed adjustments, so two rules stand in for them (issue 12; constants below):
  no speed-gain changes to a lane that leaves the route within ``EXIT_CALM_M``, and, for a
  blocked change the route needs within ``COOPERATE_M``, the changer follows the blocking
  target-lane leader and a blocking CAV follower follows the changer (it opens the gap).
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
  lane was made for another leader. Plans older than ``max_plan_age_s`` are never used, so the
  loop withholds the leader's V2V link for ``max_plan_age_s`` after its lane change.
* **Backend**: the MPC fleet interface of ``pipeline.control.mpc.fleet``, with the PV's
  identity per step (``leader_key``) so that the controller's leader-change rules apply. Both
  backends implement them (``mpc.backend``, default "auto": the compiled one when it can be
  built, else Python; the run records which one ran, as on the single-lane road).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.config import Workflow
from pipeline.control.mpc.fleet import LANE_END_KEY
from pipeline.traffic import scenario as scn
from pipeline.traffic.loop import LeaderInputs, Observation, RunResult, VehicleCalls
from pipeline.traffic.recorder import Recorder

# A CAV whose lane ends before its route needs it to have changed lane brakes for the lane end
# from the distance at which this deceleration stops it (2-3 m/s^2 is firm but comfortable
# braking; ISO 15622 ACC systems may brake at up to 3.5 m/s^2 on their own).
LANE_END_DECEL_MPS2 = 3.0
LANE_END_MARGIN_M = 20.0

# Route-bound lane changes of CAVs (issue 12). The MPC sets the acceleration every step, so a
# CAV never gets SUMO's lane-change speed adjustments (LC2013 slows a blocked changer down to a
# gap and slows a cooperating follower down to open one): a blocked strategic change (to the
# off-ramp) never completed and CAVs stood at the lane end at the diverge. Two rules:
# * No speed gain away from the route: within EXIT_CALM_M of where the lane to its left stops
#   leading along its route, a CAV's speed-gain changes are off (SUMO lane-change mode bits
#   4-5 = 0; strategic, cooperative, keep-right and the sublane/respect bits stay SUMO's
#   default, 0b011001010101 = 1621). 3000 m covers freeway3's 2.6 km from merge to diverge
#   and is, to our understanding (not checked against SUMO's source here), about the range of
#   SUMO's best-lanes look-ahead, beyond which a route need is not seen anyway.
# * Gaps for a blocked change: a CAV on a lane its route must leave within COOPERATE_M whose
#   change is blocked (getLaneChangeState) takes the blocking target-lane leader as its leader
#   (it drops back behind it), and a blocking target-lane follower that is a CAV takes the
#   changer as its leader (it opens the gap), as LC2013's own drivers do by speed.
LC_MODE_DEFAULT = 0b011001010101
LC_MODE_NO_SPEED_GAIN = LC_MODE_DEFAULT & ~0b110000
EXIT_CALM_M = 3000.0
COOPERATE_M = 500.0
_LCA_STRATEGIC = 8  # libsumo's LCA_* constants (traci.constants), state bits
_LCA_BLOCKED_LEADER = {-1: 2048, 1: 512}  # by right / left leader
_LCA_BLOCKED_FOLLOWER = {-1: 4096, 1: 1024}


@dataclass
class NetworkRunResult(RunResult):
    """A run on a user's network: the road's facts plus what only a network has."""

    route_length_m: dict[str, float] = field(default_factory=dict)
    # vehicle -> (route edges, cv_start_m, cv_end_m) on its own route (schema.VEHICLES)
    control_volume_m: dict[str, tuple[str, float, float]] = field(default_factory=dict)
    teleports: int = 0
    lane_changes: int = 0


def lookahead_m(settings, v_max_mps: float) -> float:
    """How far ahead a leader still matters to the MPC: its longest horizon at the top speed,
    plus the distance reference (beyond that its prediction cannot reach the leader)."""
    stages = max(settings.anticipative.horizon_stages, settings.connected.horizon_stages)
    return stages * settings.stage_dt_s * v_max_mps + settings.anticipative.distance_ref_m + 10.0


class NetworkRoad:
    """``wf.road.network`` for the loop; see the module docstring."""

    def __init__(self, wf: Workflow, sc: scn.Scenario, demand: scn.Demand, traci,
                 calls: VehicleCalls, fleet) -> None:
        # the lookahead and the V2V plan rules come from the MPC's settings, with any CAVs
        from pipeline.control.mpc.settings import mpc_settings

        self.settings = settings = mpc_settings(wf).for_scenario(sc.penetration)
        net, _ = scn.network_files(wf)
        self.wf = wf
        self.scenario_id = sc.scenario_id
        self.traci, self.veh, self.calls = traci, traci.vehicle, calls
        self.edge_len = {e: info.length_m for e, info in net.edges.items()}
        self.cav_factor = sc.cav_max_speed_mps / wf.road.speed_limit_mps
        top_speed = max(i.speed_mps for i in net.edges.values()) * max(
            self.cav_factor, 1.0 + wf.humans.desired_speed_above_mps / wf.road.speed_limit_mps)
        self.look_m = lookahead_m(settings, top_speed)
        self.index_of = {v: i for i, v in enumerate(demand.vehicle_id)}
        self.is_cav = np.asarray(demand.is_cav, dtype=bool)
        n_all = len(demand.vehicle_id)
        self.front0 = np.zeros(n_all)  # front bumper's lane position at insertion
        self.min_gap = np.zeros(n_all)
        self.last_edge = np.full(n_all, -1, np.int64)
        self.last_lane = np.full(n_all, -1, np.int64)
        self.lane_changed_at = np.full(n_all, -np.inf)
        self.route_len: dict[str, float] = {}
        self.cv: dict[str, tuple[str, float, float]] = {}
        self.edge_code: dict[str, int] = {}
        self.edge_names: list[str] = []
        # (route, lane) -> where the route must have left the lane, and in which direction
        self.lane_end_cache: dict[tuple[str, str], tuple[float, int]] = {}
        # the CAV's speed-gain changes are off (LC_MODE_NO_SPEED_GAIN)
        self.lc_calm = np.zeros(n_all, bool)
        self.lane_speed: dict[str, float] = {}
        self.lane_count: dict[str, int] = {}
        self.teleports = self.lane_changes = 0
        self.plan_hold_s = settings.max_plan_age_s
        # this step's per-row facts (observe), read by the leader hooks of the same step
        self.edges: list[str] = []
        self.lanes: list[str] = []
        self.l_idx = np.zeros(0, np.int64)
        self.row: dict[str, int] = {}

    def code(self, edge: str) -> int:
        c = self.edge_code.get(edge)
        if c is None:
            c = self.edge_code[edge] = len(self.edge_names)
            self.edge_names.append(edge)
        return c

    def lane_end_dir(self, vid: str, lane: str) -> tuple[float, int]:
        """Where (from the lane's start) the ego must have left ``lane`` (inf if it need not),
        and the direction it must change to (-1 right, +1 left, 0 none)."""
        key = (self.veh.getRouteID(vid), lane)
        hit = self.lane_end_cache.get(key)
        if hit is None:
            hit = (np.inf, 0)
            for b in self.veh.getBestLanes(vid):
                if b[0] == lane and b[3] != 0:  # offset != 0: the route does not continue here
                    hit = (float(b[1]), 1 if b[3] > 0 else -1)
            self.lane_end_cache[key] = hit
        return hit

    def lane_end(self, vid: str, lane: str) -> float:
        return self.lane_end_dir(vid, lane)[0]

    def n_lanes(self, edge: str) -> int:
        c = self.lane_count.get(edge)
        if c is None:
            c = self.lane_count[edge] = self.traci.edge.getLaneNumber(edge)
        return c

    def on_depart(self, vid: str, k: int) -> None:
        veh = self.veh
        x_lane = veh.getLanePosition(vid)
        self.front0[k] = x_lane - veh.getDistance(vid)
        route = veh.getRoute(vid)
        self.route_len[vid] = x_lane + veh.getDrivingDistance(vid, route[-1],
                                                              self.edge_len[route[-1]])
        self.min_gap[k] = veh.getMinGap(vid)
        self.cv[vid] = (" ".join(route),) + _control_volume(veh, vid, route, self.route_len[vid],
                                                            self.wf, self.edge_len)

    def after_events(self) -> None:
        self.teleports += self.traci.simulation.getStartingTeleportNumber()

    def observe(self, t: float) -> Observation | None:
        ids = self.veh.getIDList()
        n = len(ids)
        if n == 0:
            return None
        c = self.calls
        idx = np.fromiter(map(self.index_of.__getitem__, ids), np.int64, n)
        pos = np.fromiter(map(c.getDistance, ids), float, n) + self.front0[idx]
        spd = np.fromiter(map(c.getSpeed, ids), float, n)
        acc = np.fromiter(map(c.getAcceleration, ids), float, n)
        self.edges = edges = list(map(c.getRoadID, ids))
        self.lanes = list(map(c.getLaneID, ids))
        e_code = np.fromiter(map(self.code, edges), np.int64, n)
        self.l_idx = l_idx = np.fromiter(map(c.getLaneIndex, ids), np.int64, n)
        # Lane changes: same edge, other lane (an edge change is not one).
        changed = (self.last_edge[idx] == e_code) & (self.last_lane[idx] != l_idx)
        self.lane_changes += int(changed.sum())
        self.lane_changed_at[idx[changed]] = t
        self.last_edge[idx], self.last_lane[idx] = e_code, l_idx
        lead = np.full(n, -1, np.int64)
        gap = np.full(n, np.nan)
        self.row = row = {v: i for i, v in enumerate(ids)}
        get_leader, look_m, min_gap = c.getLeader, self.look_m, self.min_gap
        for i, v in enumerate(ids):
            ld = get_leader(v, look_m)
            if ld and ld[0] and ld[1] + min_gap[idx[i]] <= look_m:
                j = row.get(ld[0])
                if j is not None:
                    lead[i] = j
                    gap[i] = ld[1] + min_gap[idx[i]]
        return Observation(t, ids, idx, pos, spd, acc, gap, lead, e_code, l_idx)

    def human_leaders(self, obs: Observation, hrows: np.ndarray) -> tuple:
        ids, spd, acc, lead, gap = obs.ids, obs.speed_mps, obs.accel_mps2, obs.lead, obs.gap_m
        h_gap, h_lead = gap.copy(), lead.copy()
        h_vl = np.where(lead >= 0, spd[np.maximum(lead, 0)], 0.0)
        h_al = np.where(lead >= 0, acc[np.maximum(lead, 0)], 0.0)
        # Speed mode 0 also switches off SUMO's stop at the end of a lane the route
        # must leave: as for CAVs, the lane end is a stopped obstacle once it is within
        # comfortable braking distance and nearer than the leader.
        for i in hrows.tolist():
            end = self.lane_end(ids[i], self.lanes[i])
            if end == np.inf:
                continue
            to_end = end - self.calls.getLanePosition(ids[i])
            if to_end > spd[i] ** 2 / (2 * LANE_END_DECEL_MPS2) + LANE_END_MARGIN_M:
                continue
            if not (h_lead[i] >= 0 and h_gap[i] < to_end):
                h_gap[i], h_lead[i], h_vl[i], h_al[i] = max(to_end, 0.0), i, 0.0, 0.0
        return h_gap, h_lead, h_vl[hrows], h_al[hrows]

    def cav_rows(self, obs: Observation) -> np.ndarray:
        return np.flatnonzero(self.is_cav[obs.idx])

    def cav_leaders(self, obs: Observation, cav: np.ndarray,
                    slot_of: np.ndarray) -> LeaderInputs:
        ids, idx, pos = obs.ids, obs.idx, obs.position_m
        spd, acc, lead, gap = obs.speed_mps, obs.accel_mps2, obs.lead, obs.gap_m
        edges, lanes, l_idx, row = self.edges, self.lanes, self.l_idx, self.row
        veh, is_cav, min_gap, t = self.veh, self.is_cav, self.min_gap, obs.time_s
        settings = self.settings
        m = len(cav)
        lc = lead[cav]
        hl = lc >= 0
        lc0 = np.where(hl, lc, 0)
        rear = np.where(hl, pos[cav] + gap[cav], np.nan)
        l_spd, l_acc = spd[lc0].copy(), acc[lc0].copy()
        key = np.where(hl, idx[lc0], -1)
        # V2V only behind a CAV on the same lane (or on the route's next edge),
        # and not within max_plan_age_s of its lane change.
        l_slot = np.where(hl, slot_of[idx[lc0]], -1)
        other_lane = np.array([lanes[j] != lanes[i] and edges[j] == edges[i]
                               for i, j in zip(cav.tolist(), lc0.tolist())], bool)
        recent = t - self.lane_changed_at[idx[lc0]] < self.plan_hold_s
        l_slot[other_lane | recent] = -1
        v_des = np.empty(m)
        cgap = gap[cav]  # a copy (fancy indexing): the recorded gap stays SUMO's
        yields: list[tuple[int, int, float]] = []  # (follower row, changer row, gap)
        for q, i in enumerate(cav.tolist()):
            lane = lanes[i]
            vd = self.lane_speed.get(lane)
            if vd is None:
                vd = self.lane_speed[lane] = self.traci.lane.getMaxSpeed(lane) * self.cav_factor
            v_des[q] = vd
            end, need_dir = self.lane_end_dir(ids[i], lane)
            x_lane = self.calls.getLanePosition(ids[i])
            # No speed gain to a lane that leaves the route soon (EXIT_CALM_M).
            left = f"{edges[i]}_{l_idx[i] + 1}"
            calm = (end == np.inf and not edges[i].startswith(":")
                    and l_idx[i] + 1 < self.n_lanes(edges[i])
                    and self.lane_end(ids[i], left) - x_lane < EXIT_CALM_M)
            if calm != self.lc_calm[idx[i]]:
                veh.setLaneChangeMode(ids[i], LC_MODE_NO_SPEED_GAIN if calm
                                      else LC_MODE_DEFAULT)
                self.lc_calm[idx[i]] = calm
            if end < np.inf and need_dir and end - x_lane < COOPERATE_M:
                state = veh.getLaneChangeState(ids[i], need_dir)[0]
                if state & _LCA_BLOCKED_LEADER[need_dir]:
                    nb = (veh.getRightLeaders if need_dir < 0
                          else veh.getLeftLeaders)(ids[i], True)
                    for nid, d in nb:
                        j = row.get(nid)
                        g = d + min_gap[idx[i]]
                        if j is not None and d >= 0.0 and not (hl[q] and cgap[q] <= g):
                            rear[q], l_spd[q], l_acc[q] = pos[i] + g, spd[j], acc[j]
                            key[q], l_slot[q] = idx[j], -1
                            hl[q], cgap[q] = True, g
                if state & _LCA_BLOCKED_FOLLOWER[need_dir]:
                    nb = (veh.getRightFollowers if need_dir < 0
                          else veh.getLeftFollowers)(ids[i], True)
                    for nid, d in nb:
                        j = row.get(nid)
                        if j is not None and d >= 0.0 and is_cav[idx[j]]:
                            yields.append((j, i, d + min_gap[idx[j]]))
            if end < np.inf:
                to_end = end - x_lane
                brake_m = spd[i] ** 2 / (2 * LANE_END_DECEL_MPS2) + LANE_END_MARGIN_M
                if to_end > brake_m:
                    pass
                elif hl[q] and cgap[q] < to_end:
                    # A leader between the ego and the lane end does not lift the
                    # lane end: it may leave the lane (its own lane change, or a
                    # route that goes on there) and reveal the end too close to
                    # stop for (SUMO then halts the ego at the end within one
                    # step: -30..-190 m/s^2 in 1 h freeway3 runs). So the ego
                    # predicts its leader stopping at the lane end at the latest
                    # (the constant deceleration that stops it there, if that is
                    # harder than its own), anticipatively: the leader's plan may
                    # run past the end. If it leaves, the lane end takes over at
                    # the same stopping point.
                    # When that would take more than the controller's assumed
                    # leader braking, the lane end is the nearer stop: use it.
                    need = l_spd[q] ** 2 / (2.0 * max(to_end - cgap[q], 0.01))
                    if need < settings.leader_brake_mps2:
                        l_acc[q] = min(l_acc[q], -need)
                        l_slot[q] = -1
                    else:
                        rear[q], l_spd[q], l_acc[q] = pos[i] + to_end, 0.0, 0.0
                        key[q], l_slot[q] = LANE_END_KEY, -1
                else:
                    rear[q], l_spd[q], l_acc[q] = pos[i] + to_end, 0.0, 0.0
                    key[q], l_slot[q] = LANE_END_KEY, -1
        if yields:
            q_of = {i: q for q, i in enumerate(cav.tolist())}
            for j, i, g in yields:
                q = q_of[j]
                if not (rear[q] <= pos[j] + g):  # only a nearer leader (nan: none)
                    rear[q], l_spd[q], l_acc[q] = pos[j] + g, spd[i], acc[i]
                    key[q], l_slot[q] = idx[i], -1
        return LeaderInputs(rear, l_spd, l_acc, l_slot, v_des, key)

    def result(self, rec: Recorder, **facts) -> NetworkRunResult:
        rec.edge_names = self.edge_names or ["road"]
        return NetworkRunResult(
            trajectory=rec.table(self.scenario_id), **facts, route_length_m=self.route_len,
            control_volume_m=self.cv, teleports=self.teleports, lane_changes=self.lane_changes)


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
