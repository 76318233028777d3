"""Traffic-stage time of the paper grid (workflows/paper.toml): the 2000 veh/h column measured
for every penetration and controller (one seed), the rest extrapolated (issue 13: <= 2 h).

MEASURED, for each controller (mpc, acc, cacc) and each penetration given (default: all 11 of
the paper), one scenario at 2000 veh/h and seed 1 through the traffic stage's ``run_one`` (SUMO
+ controller + metrics + Parquet), ``--duration`` seconds after warm-up, each in its own
process (libsumo holds one simulation per process), ``--workers`` at a time: per scenario its
CPU time (the process's own incl. its start-up, robust on a shared machine), wall time, collisions, SUMO
interventions and MPC fallback share, and the CPU time scaled to the paper's 1 h by simulated
time (warm-up included).

EXTRAPOLATED (each assumption printed with the total):

* penetrations not measured: linear interpolation in penetration between measured ones;
* flows below 2000 veh/h: CPU time proportional to the flow (vehicle-steps scale with the
  number of vehicles; at lower flows they also travel faster, so this is on the safe side);
* seeds: x3 (the paper's seeds 1-3 cost the same on average);
* travel-time normalisation: every grid point with CAVs runs ``--trials`` traffic runs in
  total (measured on a study with ``--trials-from DIR/normalisation.parquet``: the mean of its
  ``iterations`` column), the all-human runs once per flow and seed;
* two workers on the 2 cores: wall = CPU / 2 (an otherwise idle machine; docs/field-notes.md measured
  2.07x from 1 to 2 workers for the energy stage); with ``--workers 2`` the cores' worth the
  batch actually got is printed too, with the wall time at that rate;
* each scenario's process start-up (fork, libsumo import, SUMO start) is counted once per run,
  unscaled, as the traffic stage runs every scenario in a fresh process.

The energy and report stages are not included (see benchmarks/bench_energy.py).

Usage: python benchmarks/bench_paper_grid.py [--duration 300] [--penetrations all|0,0.5,1]
       [--controllers mpc,acc,cacc] [--trials 3 | --trials-from runs/x/normalisation.parquet]
       [--workers 2] [--set humans.model=sumo-w99 ...]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from pipeline.workflow import load_workflow
from pipeline.traffic.scenario import Scenario
from pipeline.traffic.stage import run_one

PAPER_FLOWS = [500, 750, 1000, 1250, 1500, 1750, 2000]
PAPER_PENETRATIONS = [i / 10 for i in range(11)]
PAPER_SEEDS = 3
TARGET_H = 2.0  # issue 13


def _measure(duration_s: float, sc: Scenario, out: str, sets: tuple[str, ...] = ()) -> dict:
    """One scenario in this (fresh) process: run_one plus its own CPU and wall time."""
    wf = load_workflow("workflows/paper.toml", [f"study.duration_s={duration_s}", *sets])
    w0, c0 = time.perf_counter(), time.process_time()
    row = run_one(wf, sc, Path(out))
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    ru = resource.getrusage(resource.RUSAGE_SELF)  # this process since its fork: start-up too
    return {"row": row, "wall_s": wall, "cpu_s": cpu, "cpu_proc_s": ru.ru_utime + ru.ru_stime}


def _trials(a) -> tuple[float, str]:
    if a.trials_from:
        import pandas as pd

        t = pd.read_parquet(a.trials_from)
        t = t[t["penetration"] > 0]
        return float(t["iterations"].mean()), (f"measured: mean of {len(t)} grid points in "
                                               f"{a.trials_from}")
    return a.trials, "assumed (--trials)"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--penetrations", default="all")
    ap.add_argument("--controllers", default="mpc,acc,cacc")
    ap.add_argument("--trials", type=float, default=3.0)
    ap.add_argument("--trials-from", default=None)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], dest="sets",
                    help="KEY=VALUE workflow override, e.g. humans.model=sumo-w99 (repeatable)")
    a = ap.parse_args()
    pens = PAPER_PENETRATIONS if a.penetrations == "all" else [float(x) for x in a.penetrations.split(",")]
    ctrls = a.controllers.split(",")
    wf = load_workflow("workflows/paper.toml", [f"study.duration_s={a.duration}", *a.sets])
    todo = [Scenario(2000.0, p, 1, ctrl if p > 0 else "none", wf.cav.max_speed_mps)
            for ctrl in ctrls for p in pens if p > 0 or ctrl == ctrls[0]]
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as d:
        b0 = time.perf_counter()
        # One process per scenario (max_tasks_per_child=1): libsumo holds one simulation.
        with ProcessPoolExecutor(a.workers, max_tasks_per_child=1) as pool:
            futs = {sc.scenario_id: pool.submit(_measure, a.duration, sc, d, tuple(a.sets)) for sc in todo}
            for sc in todo:
                r = results[sc.scenario_id] = futs[sc.scenario_id].result()
                row = r["row"]
                sim_s = row["warmup_end_s"] + a.duration
                # The run scales with simulated time; the process start-up does not.
                r["cpu_1h_s"] = (r["cpu_proc_s"] - r["cpu_s"]
                                 + r["cpu_s"] * (row["warmup_end_s"] + 3600.0) / sim_s)
                print(f"measured {sc.scenario_id:24s} sim {sim_s:6.0f} s: CPU {r['cpu_s']:6.1f} s, "
                      f"wall {r['wall_s']:6.1f} s -> 1 h: CPU {r['cpu_1h_s']:6.1f} s "
                      f"({sim_s / r['cpu_s']:.0f}x real time on one core); collisions "
                      f"{row['collisions']}, SUMO interventions {row['sumo_interventions']}, "
                      f"fallback share {row.get('cav_fallback_share', 0.0) or 0.0:.4%}", flush=True)
        batch_wall = time.perf_counter() - b0
    batch_cpu = sum(r["cpu_proc_s"] for r in results.values())
    delivered = batch_cpu / batch_wall  # cores' worth of CPU the batch got
    print(f"batch: {len(todo)} scenarios, {batch_cpu:.0f} CPU-s (scenario processes incl. "
          f"start-up) in {batch_wall:.0f} s wall on {a.workers} worker(s): the workers got "
          f"{delivered:.2f} cores' worth (2.0 = both cores of an idle machine)")

    trials, trials_note = _trials(a)
    cpu_1h = {(sc.cav_controller if sc.penetration > 0 else "none", sc.penetration):
              results[sc.scenario_id]["cpu_1h_s"] for sc in todo}
    human = cpu_1h[("none", 0.0)] if ("none", 0.0) in cpu_1h else None
    flow_scale = sum(f / 2000.0 for f in PAPER_FLOWS)
    total_cpu = (human or 0.0) * PAPER_SEEDS * flow_scale
    for ctrl in ctrls:
        pts = sorted((p, c) for (k, p), c in cpu_1h.items() if k == ctrl)
        if human is not None:
            pts = [(0.0, human)] + pts
        xs, ys = [p for p, _ in pts], [c for _, c in pts]
        measured = set(xs)
        col = [float(np.interp(p, xs, ys)) for p in PAPER_PENETRATIONS]
        print(f"{ctrl}: 2000 veh/h column, 1 h, one seed (* = interpolated): "
              + ", ".join(f"{100 * p:.0f}%: {c:.0f} s{'' if p in measured else '*'}"
                          for p, c in zip(PAPER_PENETRATIONS, col)))
        total_cpu += sum(col[1:]) * trials * PAPER_SEEDS * flow_scale
    wall_h = total_cpu / 2.0 / 3600
    print(f"extrapolated: flows < 2000 veh/h ~ flow (x{flow_scale:.3f} of the 2000 column), "
          f"{PAPER_SEEDS} seeds, normalisation {trials:.2f} traffic runs per CAV grid point "
          f"({trials_note}), 2 workers = 2 cores (idle machine)")
    print(f"paper grid, traffic stage: {total_cpu / 3600:.2f} CPU-hours -> {wall_h:.2f} h wall on "
          f"2 workers (target <= {TARGET_H:.0f} h: {'met' if wall_h <= TARGET_H else 'NOT met'})")
    if a.workers >= 2:
        print(f"  at the {delivered:.2f} cores this run's workers got: "
              f"{total_cpu / delivered / 3600:.2f} h wall")


if __name__ == "__main__":
    main()
