"""``pipeline export fcd``: a stored scenario's trajectories as SUMO FCD XML, with x/y.

The trajectories store each vehicle's front-bumper distance along its route (``position_m``),
its edge and lane index; SUMO's floating-car data holds map coordinates. This module converts
one into the other, so a run can be replayed or compared with SUMO's tools that read FCD
(sumolib, ``traceExporter.py``, sumo-gui through them):

* on the generated single-lane road the lane is straight: ``x = position_m``, ``y`` is the
  lane's centre line (``pipeline.traffic.scenario.network_xml``);
* on a user's network (``road.network``, read with sumolib) each row is placed on its lane's
  shape at ``position_m`` minus where its edge starts along the vehicle's route: the sum of
  the route's earlier edges and of the internal junction lanes between them (what SUMO's
  odometer, from which ``position_m`` is made, counts; ``pipeline.traffic.netsim``).

Times, speeds, accelerations are written as stored (SI units, SUMO's FCD attribute names).
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd
import sumolib

from pipeline import catalog, store
from pipeline.errors import InputError
from pipeline.traffic.scenario import LANE_ID

ROAD_Y_M = -1.60  # the generated lane's centre line (scenario.network_xml)


def _edge_starts(net, route: list[str]) -> dict[str, float]:
    """Distance from the route's start to the start of each of its edges, internal junction
    lanes included (keyed by edge id; internal edges by their own id)."""
    starts, x = {}, 0.0
    for k, e in enumerate(route):
        starts[e] = x
        edge = net.getEdge(e)
        x += edge.getLength()
        if k + 1 < len(route):
            conns = edge.getOutgoing().get(net.getEdge(route[k + 1]), [])
            via = conns[0].getViaLaneID() if conns else ""
            while via:  # a junction may hold several internal lanes in a row
                lane = net.getLane(via)
                starts.setdefault(lane.getEdge().getID(), x)
                x += lane.getLength()
                nxt = lane.getOutgoing()
                via = nxt[0].getViaLaneID() if nxt else ""
    return starts


def _network_xy(traj: pd.DataFrame, vehicles: pd.DataFrame, network: str) -> np.ndarray:
    net = sumolib.net.readNet(network, withInternal=True)
    routes = dict(zip(vehicles["vehicle_id"], vehicles["route_edges"].str.split()))
    xy = np.full((len(traj), 2), np.nan)
    cache: dict[tuple, dict[str, float]] = {}
    for i, (vid, edge, lane, pos) in enumerate(zip(traj["vehicle_id"], traj["edge_id"],
                                                   traj["lane_index"], traj["position_m"])):
        route = tuple(routes.get(vid, ()))
        starts = cache.get(route)
        if starts is None:
            starts = cache[route] = _edge_starts(net, list(route))
        if edge not in starts:
            continue
        shape = net.getLane(f"{edge}_{int(lane)}").getShape()
        xy[i] = sumolib.geomhelper.positionAtShapeOffset(shape, max(0.0, pos - starts[edge]))
    return xy


def fcd_xml(traj: pd.DataFrame, xy: np.ndarray, lanes: list[str]) -> str:
    """FCD XML of the rows of ``traj`` (any order) at coordinates ``xy``."""
    order = np.lexsort((traj["vehicle_id"].to_numpy(), traj["time_s"].to_numpy()))
    t = traj["time_s"].to_numpy()[order]
    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           "<!-- pipeline export fcd: trajectories of the CAV energy pipeline -->",
           "<fcd-export>"]
    vids, spd, acc = (traj[c].to_numpy()[order] for c in ("vehicle_id", "speed_mps",
                                                          "accel_mps2"))
    pos, ctrl = traj["position_m"].to_numpy()[order], traj["controller"].to_numpy()[order]
    xs, ys, ln = xy[order, 0], xy[order, 1], np.asarray(lanes, dtype=object)[order]
    current = None
    for k in range(len(order)):
        if t[k] != current:
            if current is not None:
                out.append("    </timestep>")
            current = t[k]
            out.append(f'    <timestep time="{t[k]:.2f}">')
        if not np.isfinite(xs[k]):
            continue
        out.append(f"        <vehicle id={quoteattr(str(vids[k]))} x=\"{xs[k]:.2f}\" "
                   f"y=\"{ys[k]:.2f}\" speed=\"{spd[k]:.4f}\" acceleration=\"{acc[k]:.4f}\" "
                   f"pos=\"{pos[k]:.2f}\" lane={quoteattr(str(ln[k]))} "
                   f"type={quoteattr(str(ctrl[k]))}/>")
    if current is not None:
        out.append("    </timestep>")
    out.append("</fcd-export>")
    return "\n".join(out) + "\n"


def export_fcd(out_dir: Path, scenario_id: str, dest: Path | None = None) -> Path:
    """Write scenario ``scenario_id`` of the output folder as FCD XML; returns its path
    (default ``out_dir/fcd/<scenario_id>.fcd.xml``)."""
    out_dir = Path(out_dir)
    known = catalog.trajectories.list_partitions(out_dir)
    if scenario_id not in known:
        raise InputError(f"{out_dir}: no scenario '{scenario_id}'; known: "
                         f"{', '.join(known) or 'none (run the traffic stage first)'}")
    road = catalog.read_manifest(out_dir).get("config", {}).get("road", {})
    traj = catalog.trajectories.read_partition(
        out_dir, scenario_id, columns=["vehicle_id", "time_s", "position_m", "speed_mps",
                                       "accel_mps2", "controller", "edge_id", "lane_index"])
    if road.get("network"):
        vehicles = catalog.vehicles.read_partition(out_dir, scenario_id)
        xy = _network_xy(traj, vehicles, road["network"])
        lanes = [f"{e}_{int(i)}" for e, i in zip(traj["edge_id"], traj["lane_index"])]
    else:
        p = traj["position_m"].to_numpy(np.float64)
        xy = np.column_stack([p, np.full(len(p), ROAD_Y_M)])
        lanes = [LANE_ID] * len(traj)
    dest = Path(dest) if dest is not None else catalog.fcd.path(out_dir) / f"{scenario_id}.fcd.xml"
    dest.parent.mkdir(parents=True, exist_ok=True)
    store.write_text_atomic(fcd_xml(traj, xy, lanes), dest)
    return dest
