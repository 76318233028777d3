"""Traffic-stage time of the paper grid (workflows/paper.toml), measured at 2000 veh/h, extrapolated.

Measures, for each controller (mpc, acc, cacc) and each penetration given, one scenario at 2000
veh/h and seed 1 through the traffic stage's ``run_one`` (SUMO + controller + metrics + Parquet),
for ``--duration`` seconds after warm-up; prints wall and CPU time, and the CPU time scaled to
the paper's 1 h (by simulated time, warm-up included). Then extrapolates the whole grid's traffic
stage, saying every assumption:

* penetrations not measured: linear interpolation in penetration between measured ones;
* flows below 2000 veh/h: CPU time proportional to the flow (vehicle-steps scale with the
  number of vehicles; at lower flows they also travel faster, so this is on the safe side);
* seeds: x3; travel-time normalisation: every grid point with CAVs runs ``--trials`` traffic
  runs in total (the default search needs 2-4), the all-human runs once per flow and seed;
* two workers on the 2 cores: wall = CPU / 2 (only when the machine is otherwise idle).

The energy and report stages are not included (see benchmarks/bench_energy.py).

Usage: python benchmarks/bench_paper_grid.py [--duration 300] [--penetrations 0,0.3,0.7,1]
       [--controllers mpc,acc,cacc] [--trials 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.config import load_workflow
from pipeline.traffic.scenario import Scenario
from pipeline.traffic.stage import run_one

PAPER_FLOWS = [500, 750, 1000, 1250, 1500, 1750, 2000]
PAPER_PENETRATIONS = [i / 10 for i in range(11)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--penetrations", default="0,0.3,0.7,1")
    ap.add_argument("--controllers", default="mpc,acc,cacc")
    ap.add_argument("--trials", type=float, default=3.0)
    a = ap.parse_args()
    pens = [float(x) for x in a.penetrations.split(",")]
    ctrls = a.controllers.split(",")
    wf = load_workflow("workflows/paper.toml", [f"study.duration_s={a.duration}"])
    cpu_1h: dict[tuple[str, float], float] = {}
    with tempfile.TemporaryDirectory() as d:
        for ctrl in ctrls:
            for p in pens:
                if p == 0.0 and ctrl != ctrls[0]:
                    cpu_1h[(ctrl, p)] = cpu_1h[(ctrls[0], p)]
                    continue
                sc = Scenario(2000.0, p, 1, ctrl if p > 0 else "none", wf.cav.max_speed_mps)
                w0, c0 = time.perf_counter(), time.process_time()
                row = run_one(wf, sc, Path(d))
                wall, cpu = time.perf_counter() - w0, time.process_time() - c0
                sim_s = row["warmup_end_s"] + a.duration
                scale = (row["warmup_end_s"] + 3600.0) / sim_s
                cpu_1h[(ctrl, p)] = cpu * scale
                print(f"{sc.scenario_id:24s} sim {sim_s:6.0f} s: wall {wall:6.1f} s, CPU {cpu:6.1f} s"
                      f" -> 1 h: CPU {cpu * scale:6.1f} s; collisions {row['collisions']}, "
                      f"interventions {row['sumo_interventions']}", flush=True)
    total_cpu = 0.0
    for ctrl in ctrls:
        xs = sorted(p for (c, p) in cpu_1h if c == ctrl)
        ys = [cpu_1h[(ctrl, p)] for p in xs]
        col = [float(np.interp(p, xs, ys)) for p in PAPER_PENETRATIONS]
        print(f"{ctrl}: 2000 veh/h column, 1 h, one seed (interpolated): "
              + ", ".join(f"{100 * p:.0f}%: {c:.0f} s" for p, c in zip(PAPER_PENETRATIONS, col)))
        for i, p in enumerate(PAPER_PENETRATIONS):
            if p == 0.0 and ctrl != ctrls[0]:
                continue  # the all-human runs are shared by the controllers
            trials = 1.0 if p == 0.0 else a.trials
            total_cpu += col[i] * trials * 3 * sum(f / 2000.0 for f in PAPER_FLOWS)
    print(f"paper grid, traffic stage (extrapolated, assumptions in the docstring): "
          f"{total_cpu / 3600:.2f} CPU-hours -> {total_cpu / 7200:.2f} h wall on 2 cores")


if __name__ == "__main__":
    main()
