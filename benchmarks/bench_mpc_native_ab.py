"""Compiled MPC fleet: this build against another build, same inputs, one process (issue 13).

Records the fleet's inputs in one real SUMO run per penetration (2000 veh/h, ``--duration`` s
measured), then replays the recording through a fresh fleet of this build ("new") and a fresh
fleet loaded from ``--baseline-lib`` ("base", e.g. main's cached ``fleet-*.so``), step by step
alternately (base, new, base, new, ...), so both see the same machine noise. Prints per
penetration: CPU seconds (process time) each spent in the fleet calls, per CAV vehicle-step and
per simulated hour, the ratio base/new, the mean OSQP iterations, and whether the two gave
bit-identical commands, statuses and iterations (they must, for a change sold as a pure
speed-up). The controller is most of a mixed MPC run's CPU, the rest (SUMO, the Python loop,
recording) is untouched by the fleet library: the whole-run line puts the recording run's CPU
(measured, new build) next to the same run with the base fleet's replay CPU swapped in.

Usage: python benchmarks/bench_mpc_native_ab.py --baseline-lib PATH [--duration 300]
       [--penetrations 0.3,0.5,0.7,0.9] [--flow 2000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.control.mpc.settings import mpc_settings
from pipeline.workflow import load_workflow
from pipeline.control.mpc.native import NativeFleet
from pipeline.control.mpc.replay import _OUT, RecordingFleet, replay_alternating
from pipeline.traffic.scenario import Scenario
from pipeline.traffic.sim import run_scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline-lib", required=True, help="a fleet-*.so built from another tree")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--flow", type=float, default=2000.0)
    ap.add_argument("--penetrations", default="0.3,0.5,0.7,0.9")
    a = ap.parse_args()
    wf = load_workflow(None, [f"study.duration_s={a.duration}"])
    for pen in (float(p) for p in a.penetrations.split(",")):
        sc = Scenario(a.flow, pen, 1, "mpc", wf.cav.max_speed_mps)
        settings = mpc_settings(wf).for_scenario(sc.penetration)  # as the traffic stage runs it
        rec_fleet = RecordingFleet(NativeFleet(settings))
        c0 = time.process_time()
        run = run_scenario(wf, sc, fleet=rec_fleet)
        run_cpu_s = time.process_time() - c0  # the whole run (SUMO, loop, recording, new fleet)
        fleets = {"base": NativeFleet(settings, library=a.baseline_lib),
                  "new": NativeFleet(settings)}
        cpu, cat = replay_alternating(fleets, rec_fleet.recording)
        same = all(np.array_equal(cat["base"][o], cat["new"][o]) for o in _OUT)
        n = rec_fleet.recording.n_vehicle_steps
        hours = run.end_s / 3600.0
        print(f"{100 * pen:3.0f} % MPC ({run.end_s:.0f} s simulated, {n} CAV steps, mean iterations "
              f"{cat['new']['iterations'].mean():.1f}, collisions {run.collisions}, SUMO "
              f"interventions {run.sumo_interventions}, fallback steps {run.fallback_steps}): fleet CPU "
              f"base {cpu['base']:.2f} s ({1e6 * cpu['base'] / n:.1f} us/step, "
              f"{cpu['base'] / hours:.1f} s per sim h), new {cpu['new']:.2f} s "
              f"({1e6 * cpu['new'] / n:.1f} us/step, {cpu['new'] / hours:.1f} s per sim h), "
              f"base/new {cpu['base'] / cpu['new']:.2f}x; outputs bit-identical: {same}; new build "
              f"straight-line KKT solvers: {fleets['new'].fast_kkt_solvers()}/4", flush=True)
        # Whole run: measured with the new build (its recording overhead included), and the
        # same run with the base fleet's replay CPU in place of the new one's (an estimate: the
        # rest of the run does not depend on the fleet library).
        other = run_cpu_s - cpu["new"]
        print(f"     whole run CPU per simulated hour: new {run_cpu_s / hours:.1f} s (measured); "
              f"base {(other + cpu['base']) / hours:.1f} s (estimated: the run minus the new "
              f"fleet's replay CPU plus the base fleet's); base/new "
              f"{(other + cpu['base']) / run_cpu_s:.2f}x", flush=True)


if __name__ == "__main__":
    main()
