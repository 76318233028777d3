"""Scenario measures under METHOD section 5's rules, computed from a run's trajectories.

- Warm-up: the measured window starts when the first vehicle leaves the network and lasts
  ``study.duration_s``.
- Control volume: ``[boundary_m, length_m - boundary_m]``; every measure drops both ends.
- Supported flux: vehicles SUMO actually inserted during the window, per hour (demand that
  could not enter waits in SUMO's insertion queue outside the network and is not counted).
- Travel time: time to cross the control volume, for vehicles that enter it at or after the
  window start and leave it before the window end (crossings interpolated between 0.1 s steps).
- Headway: per vehicle, the mean space headway (front to front, m) while inside the control
  volume and within the window.
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def crossing_times(traj: pd.DataFrame, x_m: float) -> pd.Series:
    """Per vehicle, the (linearly interpolated) time its front bumper passes ``x_m``."""
    df = traj[["vehicle_id", "time_s", "position_m"]]
    vid = df["vehicle_id"].to_numpy()
    t = df["time_s"].to_numpy()
    x = df["position_m"].to_numpy()
    # Rows are per step, vehicles interleaved: sort once by (vehicle, time).
    order = np.lexsort((t, vid))
    vid, t, x = vid[order], t[order], x[order]
    same = vid[1:] == vid[:-1]
    cross = same & (x[:-1] < x_m) & (x[1:] >= x_m)
    i = np.flatnonzero(cross)
    frac = (x_m - x[i]) / np.maximum(x[i + 1] - x[i], 1e-9)
    tc = t[i] + frac * (t[i + 1] - t[i])
    return pd.Series(tc, index=pd.Index(vid[i], name="vehicle_id"), name=f"t_at_{x_m:g}")


def travel_times(traj: pd.DataFrame, x_in_m: float, x_out_m: float, t0_s: float,
                 t1_s: float) -> pd.Series:
    """Control-volume travel time (s) of every vehicle that crossed it within [t0, t1]."""
    t_in = crossing_times(traj, x_in_m)
    t_out = crossing_times(traj, x_out_m)
    both = pd.concat([t_in.rename("t_in"), t_out.rename("t_out")], axis=1, join="inner")
    ok = (both["t_in"] >= t0_s) & (both["t_out"] <= t1_s)
    return (both["t_out"] - both["t_in"])[ok].rename("travel_time_s")


def window_mask(traj: pd.DataFrame, x_in_m: float, x_out_m: float, t0_s: float,
                t1_s: float) -> np.ndarray:
    t = traj["time_s"].to_numpy()
    x = traj["position_m"].to_numpy()
    return (t >= t0_s) & (t <= t1_s) & (x >= x_in_m) & (x <= x_out_m)


def space_headways(traj: pd.DataFrame, length_m: float, x_in_m: float, x_out_m: float,
                   t0_s: float, t1_s: float) -> pd.DataFrame:
    """Per vehicle: mean space headway (gap + leader length) in the control volume and window."""
    m = window_mask(traj, x_in_m, x_out_m, t0_s, t1_s) & np.isfinite(traj["gap_m"].to_numpy())
    sub = traj.loc[m, ["vehicle_id", "driver", "gap_m"]]
    g = sub.groupby("vehicle_id", sort=True)
    out = pd.DataFrame({"driver": g["driver"].first(),
                        "space_headway_m": g["gap_m"].mean().astype(float) + length_m})
    return out.reset_index()


def cell_density(traj: pd.DataFrame, road_length_m: float, cell_m: float, cell_s: float,
                 t0_s: float, t1_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean vehicles per km in each (time, position) cell: (t_edges_s, x_edges_m, veh_per_km).

    Each row is one vehicle present for one simulation step, so a cell's vehicle-seconds divided
    by its duration is the mean number of vehicles in it, and dividing by its length gives
    density.
    """
    t = traj["time_s"].to_numpy()
    x = traj["position_m"].to_numpy()
    dt = float(np.median(np.diff(np.unique(t[: min(len(t), 200_000)])))) if len(t) > 1 else 0.1
    t_edges = np.arange(t0_s, t1_s + cell_s, cell_s)
    x_edges = np.arange(0.0, road_length_m + cell_m, cell_m)
    counts, _, _ = np.histogram2d(t, x, bins=[t_edges, x_edges])
    veh_per_km = counts * dt / cell_s / (cell_m / 1000.0)
    return t_edges, x_edges, veh_per_km


def scenario_row(run, traj: pd.DataFrame, wf) -> dict:
    """The SCENARIO-schema row of one run (see module docstring for the rules)."""
    sc = run.scenario
    t0 = run.warmup_end_s
    t1 = t0 + wf.study.duration_s
    x_in, x_out = wf.road.boundary_m, wf.road.length_m - wf.road.boundary_m
    dep = np.fromiter(run.depart_time_s.values(), float)
    inserted = int(((dep >= t0) & (dep < t1)).sum())
    sched = run.demand.depart_s
    demanded = int(((sched >= t0) & (sched < t1)).sum())
    tt = travel_times(traj, x_in, x_out, t0, t1)
    m = window_mask(traj, x_in, x_out, t0, t1)
    mean_speed = float(traj["speed_mps"].to_numpy()[m].mean()) if m.any() else float("nan")
    return {
        "scenario_id": sc.scenario_id, "flow_vph": sc.flow_vph, "penetration": sc.penetration,
        "seed": sc.seed, "cav_controller": sc.cav_controller,
        "cav_max_speed_mps": sc.cav_max_speed_mps, "duration_s": wf.study.duration_s,
        "demanded": demanded, "inserted": inserted,
        "supported_flow_vph": inserted / wf.study.duration_s * 3600.0,
        "mean_travel_time_s": float(tt.mean()) if len(tt) else float("nan"),
        "mean_speed_mps": mean_speed, "collisions": run.collisions,
        "sumo_interventions": run.sumo_interventions, "warmup_end_s": t0,
        "wall_time_s": run.wall_time_s, "n_vehicles": int(traj["vehicle_id"].nunique()),
        "n_cav": int(traj.loc[traj["driver"] == "cav", "vehicle_id"].nunique()),
    }
