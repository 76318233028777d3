"""The paper study end to end, timed (issue 13: the whole grid in <= 2 h on this 2-core machine).

Runs the product's own commands on ``workflows/paper.toml``, restricted with ``--set`` to a
slice of the grid (default: every flow and penetration and all three controllers, one seed, the
paper's 1 h), each as a child process on ``--workers`` workers:

1. ``pipeline run traffic``: all-human references, the travel-time normalisation search (every
   trial a full traffic run), the accepted trials copied into the dataset;
2. ``pipeline run study``: resumes the traffic stage (nothing left to run), then the energy
   stage (every vehicle through CV, EV and HEV) and the report.

For each command: wall time and the CPU time of the command and all its children (the
scenario and energy worker processes). From the outputs: traffic runs per normalised grid point
(by controller), how many points converged, collisions and SUMO interventions summed over every
traffic run made (trials included), the largest MPC fallback share, the energy rows' statuses.

Extrapolation to the whole grid (printed with the total):

* seeds: x (3 / measured seeds); seeds cost the same on average;
* flows not measured, traffic stage: each flow's traffic cost is the sum of its runs' process
  wall times (``wall_time_s`` of every reference, trial and grid run), interpolated linearly in
  flow between measured flows, and proportional to flow outside them (measured 600 s runs cost
  more than proportionally at higher flow: 6 s per trial at 500 veh/h, 37 s at 2000 veh/h, 60 %
  MPC; so proportional is on the safe side below the lowest measured flow); the measured stage
  wall time is scaled by (interpolated sum over the paper's flows / measured sum);
* flows not measured, energy and report: proportional to flow (vehicles ~ flow);
* ``--duration`` below 3600 s: x (3600 / duration) for everything, an overestimate (warm-up and
  process start-up do not grow with the measured time).

Usage: python benchmarks/bench_paper_study.py [--flows 500,...,2000] [--seeds 1]
       [--duration 3600] [--workers 2] [--out DIR (kept; default a temporary folder)]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

PAPER_FLOWS = [500, 750, 1000, 1250, 1500, 1750, 2000]
PAPER_SEEDS = 3
TARGET_H = 2.0  # issue 13


def _timed(cmd: list[str]) -> tuple[float, float, int]:
    """Wall and CPU seconds (the command and its children) of one command, and its exit code."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    rc = subprocess.run(cmd).returncode
    wall = time.perf_counter() - w0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return wall, cpu, rc


def _traffic_runs(out: Path) -> pd.DataFrame:
    """Every traffic run the study made, once each: with normalisation the all-human references
    and every trial (the dataset's CAV scenarios are copies of accepted trials)."""
    grid = pd.read_parquet(out / "scenarios.parquet")
    trials = out / "normalisation" / "scenarios.parquet"
    if not trials.exists():
        return grid
    return pd.concat([grid[grid["penetration"] == 0], pd.read_parquet(trials)],
                     ignore_index=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--flows", default=",".join(str(f) for f in PAPER_FLOWS))
    ap.add_argument("--seeds", default="1")
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    flows = [int(f) for f in a.flows.split(",")]
    seeds = [int(s) for s in a.seeds.split(",")]
    pipeline = str(Path(sys.executable).with_name("pipeline"))
    tmp = None if a.out else tempfile.TemporaryDirectory(prefix="paper_study_")
    out = Path(a.out or tmp.name) / "paper"
    sets = ["--set", f"study.flows_vph=[{','.join(map(str, flows))}]",
            "--set", f"study.seeds=[{','.join(map(str, seeds))}]",
            "--set", f"study.duration_s={a.duration}"]
    common = ["-w", "workflows/paper.toml", *sets, "--out", str(out),
              "--workers", str(a.workers), "-q"]
    print(f"slice: flows {flows} veh/h, seeds {seeds}, {a.duration:.0f} s measured, "
          f"{a.workers} workers, {os.cpu_count()} cores -> {out}", flush=True)
    stages = {}
    for name, cmd in (("traffic", [pipeline, "run", "traffic", *common]),
                      ("energy + report", [pipeline, "run", "study", *common])):
        wall, cpu, rc = _timed(cmd)
        stages[name] = (wall, cpu)
        print(f"{name:16s}: {wall / 60:6.1f} min wall, {cpu / 3600:5.2f} CPU-h "
              f"({cpu / wall:.2f} cores' worth), exit {rc}", flush=True)
        if rc != 0:
            sys.exit(f"'{' '.join(cmd)}' exited {rc}: not a valid measurement")
    wall = sum(w for w, _ in stages.values())
    cpu = sum(c for _, c in stages.values())

    norm = pd.read_parquet(out / "normalisation.parquet")
    pts = norm[norm["penetration"] > 0]
    runs = _traffic_runs(out)
    by_ctrl = ", ".join(f"{c} {g['iterations'].mean():.2f}"
                        for c, g in pts.groupby("cav_controller"))
    print(f"normalisation: {len(pts)} CAV grid points, {len(runs)} traffic runs in all; runs per "
          f"point {pts['iterations'].mean():.2f} ({by_ctrl}); converged within the tolerance "
          f"{int(pts['converged'].sum())}/{len(pts)}")
    fb = runs["cav_fallback_share"].astype(float)
    print(f"every traffic run: collisions {int(runs['collisions'].sum())}, SUMO interventions "
          f"{int(runs['sumo_interventions'].sum())}, largest MPC fallback share "
          f"{(fb.max() if fb.notna().any() else 0.0):.4%}")
    energy = pd.read_parquet(out / "energy")
    print("energy rows: " + ", ".join(f"{k} {v}" for k, v in
                                      energy["status"].str.split(":").str[0].value_counts().items()))

    per_flow = runs.groupby("flow_vph")["wall_time_s"].sum()
    knots = sorted(per_flow.index)
    cost = [float(per_flow[f]) for f in knots]

    def traffic_cost(f: float) -> float:
        if f < knots[0] or f > knots[-1]:
            edge = knots[0] if f < knots[0] else knots[-1]
            return float(per_flow[edge]) * f / edge
        return float(np.interp(f, knots, cost))

    flow_traffic = sum(traffic_cost(f) for f in PAPER_FLOWS) / sum(cost)
    flow_energy = sum(PAPER_FLOWS) / sum(flows)
    common_scale = PAPER_SEEDS / len(seeds) * 3600.0 / a.duration
    how = []
    if sorted(flows) != PAPER_FLOWS:
        how.append(f"flows: traffic x{flow_traffic:.3f} (interpolated per-flow cost: "
                   + ", ".join(f"{f:.0f}: {c / 60:.1f} min" for f, c in zip(knots, cost))
                   + f"), energy x{flow_energy:.3f} (vehicles ~ flow)")
    if len(seeds) != PAPER_SEEDS:
        how.append(f"seeds: x{PAPER_SEEDS / len(seeds):.0f}")
    if a.duration != 3600.0:
        how.append(f"duration: x{3600.0 / a.duration:.1f} (warm-up and start-up scaled too: "
                   "an overestimate)")
    grid_h = (stages["traffic"][0] * flow_traffic
              + stages["energy + report"][0] * flow_energy) * common_scale / 3600
    print(f"measured slice: {wall / 60:.1f} min wall, {cpu / 3600:.2f} CPU-h")
    print(f"paper grid, all stages: {grid_h:.2f} h wall on {a.workers} workers "
          f"(extrapolated: {'; '.join(how) or 'none, the whole grid was run'}; target <= "
          f"{TARGET_H:.0f} h: {'met' if grid_h <= TARGET_H else 'NOT met'})")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
