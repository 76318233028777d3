"""Wall time and real-time factor of one all-human 1 h scenario at 2000 veh/h (issue 2).

Usage: python benchmarks/bench_traffic.py [--flow 2000] [--duration 3600] [--penetration 0]
Prints the SUMO run alone (with full trajectory recording) and the whole scenario including
metrics and the Parquet write. ``--compare-humans`` also runs the same scenario with
``humans.model = "sumo-w99"`` (SUMO's W99, the model before issue 18) and prints both real-time
factors and their ratio, measured in one process on the same machine state.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from pipeline.workflow import load_workflow
from pipeline.traffic.scenario import Scenario
from pipeline.traffic.stage import run_one


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--flow", type=float, default=2000.0)
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--penetration", type=float, default=0.0)
    ap.add_argument("--controller", default="mpc")
    ap.add_argument("--workflow", default=None)
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--compare-humans", action="store_true")
    a = ap.parse_args()
    if a.compare_humans:
        rtf = {}
        for model in ("w99", "sumo-w99"):
            wf = load_workflow(a.workflow, [f"study.duration_s={a.duration}",
                                            f"humans.model={model}", *a.sets])
            sc = Scenario(a.flow, a.penetration, 1, a.controller, wf.cav.max_speed_mps)
            with tempfile.TemporaryDirectory() as d:
                row = run_one(wf, sc, Path(d))
            sim_s = row["warmup_end_s"] + a.duration
            rtf[model] = sim_s / row["wall_time_s"]
            print(f"humans.model={model}: {sc.scenario_id} SUMO run incl. recording "
                  f"{row['wall_time_s']:.2f} s wall for {sim_s:.0f} s, real-time factor "
                  f"{rtf[model]:.0f}x; waves {row['waves']}, collisions {row['collisions']}")
        print(f"issue 18: w99 / sumo-w99 wall-time ratio {rtf['sumo-w99'] / rtf['w99']:.2f}; "
              f"w99 at {rtf['w99']:.0f}x, target >= 200x: "
              f"{'met' if rtf['w99'] >= 200 else 'NOT met'} on this machine state (shared: "
              f"re-measure on a quiet machine; the ratio is the robust figure)")
        return
    wf = load_workflow(a.workflow, [f"study.duration_s={a.duration}", *a.sets])
    sc = Scenario(a.flow, a.penetration, 1, a.controller, wf.cav.max_speed_mps)
    with tempfile.TemporaryDirectory() as d:
        t0, c0 = time.perf_counter(), time.process_time()
        row = run_one(wf, sc, Path(d))
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
    sim_s = row["warmup_end_s"] + a.duration
    print(f"scenario {sc.scenario_id}: simulated {sim_s:.0f} s "
          f"({round(sim_s / wf.road.step_s)} steps), {row['n_vehicles']} vehicles, inserted {row['inserted']} in the window "
          f"({row['supported_flow_vph']:.0f} veh/h), collisions {row['collisions']}")
    print(f"SUMO run incl. recording: {row['wall_time_s']:.2f} s wall, "
          f"real-time factor {sim_s / row['wall_time_s']:.0f}x")
    print(f"whole scenario incl. metrics + Parquet: {total:.2f} s wall, "
          f"real-time factor {sim_s / total:.0f}x; CPU {cpu:.2f} s -> {sim_s / cpu:.0f}x on one "
          f"core (the machine is shared: CPU time is the robust figure)")
    if a.penetration == 0.0:
        # issue 13: the all-human run must not get slower (about 450x for the SUMO run before)
        rtf = sim_s / row["wall_time_s"]
        print(f"issue 18: all-human SUMO run with humans.model={wf.humans.model} {rtf:.0f}x "
              f"real time, target >= 200x: {'met' if rtf >= 200 else 'NOT met'} (wall time: "
              f"re-measure on a quiet machine)")
    if row.get("controller_time_s"):
        print(f"controller time: {row['controller_time_s']:.2f} s "
              f"({100 * row['controller_time_s'] / row['wall_time_s']:.0f}% of the run)")


if __name__ == "__main__":
    main()
