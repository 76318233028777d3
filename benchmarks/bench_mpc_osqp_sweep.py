"""OSQP settings of the compiled MPC against its defaults, on one recording (issue 23: 70 % MPC
at 2000 veh/h is the grid's costliest simulated hour).

Records the fleet's inputs in one real SUMO run (2000 veh/h, ``--penetration``, ``--duration``
s measured, the default settings), then replays the recording through a fresh compiled fleet
per variant, alternating the variants step by step so all see the same machine noise. A variant
is a comma-separated list of ``mpc.osqp`` fields (``rho=0.2,check_termination=3``). Printed per
variant: fleet CPU per CAV vehicle-step, its ratio to the defaults, the mean OSQP iterations,
and how far its commands are from the defaults' on the same inputs (open loop): the largest and
the 99.9th percentile |difference| of the commanded acceleration and the share of steps whose
status differs. Solver settings are a speed choice only while those differences stay at the
solver's tolerance; a closed-loop run then drifts as any two runs of a chaotic system do.

Usage: python benchmarks/bench_mpc_osqp_sweep.py [--penetration 0.7] [--duration 300]
       [--variant rho=0.2 ...]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from pipeline.control.mpc.native import NativeFleet
from pipeline.control.mpc.replay import RecordingFleet, replay_alternating
from pipeline.control.mpc.settings import mpc_settings
from pipeline.traffic.scenario import Scenario
from pipeline.traffic.sim import run_scenario
from pipeline.workflow import load_workflow

DEFAULT_VARIANTS = ["rho=0.05", "rho=0.2", "rho=0.4", "check_termination=3",
                    "check_termination=4", "alpha=1.8"]


def _parse(variant: str) -> dict:
    kw = {}
    for item in filter(None, variant.split(",")):
        key, value = item.split("=", 1)
        kw[key] = int(value) if value.lstrip("-").isdigit() else float(value)
    return kw


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--penetration", type=float, default=0.7)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--flow", type=float, default=2000.0)
    ap.add_argument("--variant", action="append", default=None)
    a = ap.parse_args()
    variants = a.variant or DEFAULT_VARIANTS
    wf = load_workflow(None, [f"study.duration_s={a.duration}"])
    sc = Scenario(a.flow, a.penetration, 1, "mpc", wf.cav.max_speed_mps)
    base = mpc_settings(wf).for_scenario(sc.penetration)  # as the traffic stage runs it
    rec = RecordingFleet(NativeFleet(base))
    run = run_scenario(wf, sc, fleet=rec)
    print(f"recorded {sc.scenario_id}: {run.end_s:.0f} s simulated, "
          f"{rec.recording.n_vehicle_steps} CAV vehicle-steps, collisions {run.collisions}")
    fleets = {"defaults": NativeFleet(base)}
    for v in variants:
        fleets[v] = NativeFleet(dataclasses.replace(
            base, osqp=dataclasses.replace(base.osqp, **_parse(v))))
    cpu, cat = replay_alternating(fleets, rec.recording)
    n = rec.recording.n_vehicle_steps
    ref = cat["defaults"]
    print(f"{'variant':28s} {'us/step':>8s} {'vs defaults':>11s} {'iterations':>10s} "
          f"{'max |da|':>10s} {'p99.9 |da|':>10s} {'status differs':>14s}")
    for name in fleets:
        c = cat[name]
        da = np.abs(c["accel_mps2"] - ref["accel_mps2"])
        print(f"{name:28s} {1e6 * cpu[name] / n:8.2f} {cpu['defaults'] / cpu[name]:10.2f}x "
              f"{c['iterations'].mean():10.2f} {da.max():10.2e} {np.quantile(da, 0.999):10.2e} "
              f"{np.mean(c['status'] != ref['status']):14.4%}")


if __name__ == "__main__":
    main()
