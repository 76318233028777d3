"""Real-time factor of the multi-lane freeway (workflows/freeway3.toml) next to the single-lane
road, both at 100 % MPC CAVs and their top flows, in one run (issue 12).

Usage: python benchmarks/bench_multilane.py [--duration 3600] [--penetration 1.0]
           [--single-flow 2000]

The two scenarios run one after the other in this process's children (libsumo holds one
simulation per process), so the machine's load is similar for both: compare the ratio, not the
absolute numbers (2 shared cores). Prints, per scenario, simulated time, vehicles, CAV steps,
wall time, real-time factor (simulated / wall) and controller time per CAV step.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _one(workflow: str | None, flow: float, pen: float, duration: float, backend: str) -> dict:
    import pyarrow.compute as pc

    from pipeline.config import load_workflow
    from pipeline.traffic.scenario import Scenario
    from pipeline.traffic.sim import run_scenario

    wf = load_workflow(workflow, [f"study.duration_s={duration}", f"mpc.backend={backend}"])
    sc = Scenario(flow, pen, 1, "mpc", wf.cav.max_speed_mps)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run = run_scenario(wf, sc, Path(d))
        wall = time.perf_counter() - t0
    traj = run.trajectory
    cav_steps = int(pc.sum(pc.equal(traj.column("controller"), "mpc")).as_py() or 0)
    return {"scenario": sc.scenario_id, "network": workflow or "single-lane road",
            "sim_s": run.end_s, "wall_s": wall, "ctrl_s": run.controller_time_s,
            "vehicles": len(run.depart_time_s), "cav_steps": cav_steps,
            "collisions": run.collisions, "backend": run.mpc_backend}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--penetration", type=float, default=1.0)
    ap.add_argument("--single-flow", type=float, default=2000.0)
    # Networks run the Python backend (the leader-change rules live there): the single-lane
    # road runs the same one by default, so the ratio compares scenarios, not backends.
    ap.add_argument("--single-backend", default="python", choices=("python", "native", "auto"))
    a = ap.parse_args()
    from pipeline.config import load_workflow

    fw = str(ROOT / "workflows" / "freeway3.toml")
    top = max(load_workflow(fw).study.flows_vph)
    jobs = [(None, a.single_flow, a.penetration, a.single_backend),
            (fw, top, a.penetration, "python")]
    rows = []
    for job in jobs:  # one at a time: each in a fresh process, the other core left to others
        with ProcessPoolExecutor(1) as pool:
            rows.append(pool.submit(_one, *job[:3], a.duration, job[3]).result())
    for r in rows:
        per_step = 1e6 * r["ctrl_s"] / r["cav_steps"] if r["cav_steps"] else float("nan")
        print(f"{r['network']}: {r['scenario']}, simulated {r['sim_s']:.0f} s, "
              f"{r['vehicles']} vehicles, {r['cav_steps']} CAV steps, wall {r['wall_s']:.0f} s, "
              f"real-time factor {r['sim_s'] / r['wall_s']:.2f}x, controller "
              f"{per_step:.0f} us per CAV step, collisions {r['collisions']}, backend {r['backend']}")
    single, multi = rows
    print(f"freeway3 / single-lane real-time factor ratio: "
          f"{(multi['sim_s'] / multi['wall_s']) / (single['sim_s'] / single['wall_s']):.2f}")


if __name__ == "__main__":
    main()
