"""MPC cost inside a real SUMO run (issue 3): 2000 veh/h, 100 % MPC CAVs, 1 h measured.

Prints, per controlled vehicle-step: median and p99 controller time (build + solve, the
``qp_solve_us`` recorded in the trajectories), mean OSQP iterations, fraction of failed solves
(any ``fallback_*`` status), and the run's real-time factor; plus the same controller time for
the naive implementation (a new OSQP problem set up every step), measured in the same run in
shadow on every ``--shadow-every``-th step of every vehicle with identical inputs, as a ratio.

Usage: python benchmarks/bench_mpc_sumo.py [--duration 3600] [--flow 2000] [--shadow-every 50]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from pipeline.config import load_workflow, mpc_settings
from pipeline.control.mpc import make_mpc
from pipeline.traffic.scenario import Scenario
from pipeline.traffic.sim import run_scenario


class Shadowed:
    """The production controller, with a naive twin stepped on the same inputs now and then."""

    naive_us: list[float] = []

    def __init__(self, vid, settings, naive_settings, every):
        self.ctrl = make_mpc(settings, vid)
        self.naive = make_mpc(naive_settings, vid)
        self.every, self.k = every, 0

    def step(self, time_s, ego, leader, desired_speed_mps):
        out = self.ctrl.step(time_s, ego, leader, desired_speed_mps)
        self.k += 1
        if self.k % self.every == 0:
            Shadowed.naive_us.append(self.naive.step(time_s, ego, leader,
                                                     desired_speed_mps).qp_solve_us)
        return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--flow", type=float, default=2000.0)
    ap.add_argument("--penetration", type=float, default=1.0)
    ap.add_argument("--shadow-every", type=int, default=50)
    a = ap.parse_args()
    wf = load_workflow(None, [f"study.duration_s={a.duration}"])
    settings = mpc_settings(wf)
    naive = dataclasses.replace(settings, naive_rebuild=True)
    sc = Scenario(a.flow, a.penetration, 1, "mpc", wf.cav.max_speed_mps)
    run = run_scenario(wf, sc, controller_factory=lambda v: Shadowed(v, settings, naive,
                                                                     a.shadow_every))
    t = run.trajectory.select(["driver", "qp_status", "qp_solve_us", "qp_iterations"]).to_pandas()
    cav = t[t["driver"] == "cav"]
    us = cav["qp_solve_us"].to_numpy()
    failed = cav["qp_status"].str.startswith("fallback").mean()
    sim_s = run.end_s
    naive_us = np.asarray(Shadowed.naive_us)
    # The naive twin's time is inside the run's wall time: subtract it for the real-time factor.
    wall = run.wall_time_s - naive_us.sum() / 1e6
    print(f"scenario {sc.scenario_id}: {sim_s:.0f} s simulated, {len(cav)} CAV vehicle-steps, "
          f"collisions {run.collisions}, SUMO interventions {run.sumo_interventions}")
    print(f"controller (build + solve) per vehicle-step: median {np.median(us):.1f} us, "
          f"p99 {np.percentile(us, 99):.1f} us, max {us.max():.0f} us")
    print(f"mean OSQP iterations {cav['qp_iterations'].mean():.1f}; failed solves "
          f"{100 * failed:.3f} %; statuses {cav['qp_status'].value_counts().to_dict()}")
    print(f"naive (new OSQP problem every step), {len(naive_us)} shadow steps: median "
          f"{np.median(naive_us):.1f} us, p99 {np.percentile(naive_us, 99):.1f} us -> "
          f"production is {np.median(naive_us) / np.median(us):.1f}x faster (median)")
    print(f"run wall time {wall:.1f} s (without the shadow), real-time factor "
          f"{sim_s / wall:.1f}x; controller share {run.controller_time_s / run.wall_time_s:.0%}")


if __name__ == "__main__":
    main()
