"""The human model's calibration targets (issue 18, docs/calibration.md) with PASS / FAIL.

Usage: python benchmarks/bench_calibration.py [--out runs/calibration] [--workflow
workflows/calibration.toml] [--set KEY=VALUE ...] [--no-run]

Runs the traffic stage of the calibration workflow (all-human, 1 h measured, 500-2000 veh/h,
seeds 1-3; resumable: stored scenarios are reused) and prints, per target, the measured values
per scenario and PASS / FAIL, from ``scenarios.parquet`` (pipeline/traffic/metrics.py defines
every column). Calibration runs are benchmarks, not tests: about 2-10 s each on a quiet core.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from pipeline import catalog
from pipeline.workflow import load_workflow
from pipeline.traffic.metrics import human_accel_activity, window_mask
from pipeline.traffic.stage import collect_scenarios, run_traffic

# Targets of issue 18 (the human model only; CAV results are measured, never tuned).
WAVES_PER_H_AT_2000 = 3
CONGESTED_SHARE_AT_2000 = 0.005
HARD_BRAKE_SHARE_MAX = 0.01
# "supported flow a few percent (about 2-8 %) below input" (docs/method.md section 4): the
# input is the flow the workflow asks for (VISSIM's "vehicle input", veh/h), not the Poisson
# count that one seed happened to draw (s.d. sqrt(2000) = 45 veh, 2.2 %, as wide as a third
# of the band); the drawn demand's shortfall is printed beside it.
SHORTFALL_AT_2000 = (0.02, 0.08)
ENTRY_TOLERANCE = 0.01  # "all demand enters": inserted >= 99 % of the demanded in the window
# Ordinary following at v >= 10 m/s, mean |a| at the 0.1 s step: at most SUMO's W99 level
# (0.51-0.54 m/s^2 at 2000 veh/h, docs/calibration.md) + 10 %; for scale, the EPA's US06
# (aggressive high-speed driving) has 0.45 m/s^2 at v >= 10 m/s (1 Hz).
MEAN_ABS_ACCEL_MAX_MPS2 = 0.60


def with_activity(df: pd.DataFrame, out: Path, wf) -> pd.DataFrame:
    """Add the humans' acceleration activity (pipeline.traffic.metrics.human_accel_activity)
    of every scenario, from its stored trajectories (control volume and window)."""
    x_in, x_out = wf.road.boundary_m, wf.road.length_m - wf.road.boundary_m
    rows = []
    for r in df.itertuples():
        traj = catalog.trajectories.read_partition(out, r.scenario_id, columns=[
            "vehicle_id", "time_s", "position_m", "speed_mps", "accel_mps2", "driver"])
        m = window_mask(traj, x_in, x_out, r.warmup_end_s, r.warmup_end_s + r.duration_s)
        rows.append(human_accel_activity(traj, m))
    return pd.concat([df.reset_index(drop=True), pd.DataFrame(rows)], axis=1)


def _line(name: str, ok: bool, detail: str) -> bool:
    print(f"{'PASS' if ok else 'FAIL'}  {name}: {detail}")
    return ok


def report(df: pd.DataFrame) -> bool:
    df = df[df["penetration"] == 0.0].sort_values(["flow_vph", "seed"])
    per_h = df["waves"] / (df["duration_s"] / 3600.0)
    short = 1.0 - df["inserted"] / (df["flow_vph"] * df["duration_s"] / 3600.0)
    short_drawn = 1.0 - df["inserted"] / df["demanded"]
    oks = []
    print(f"human model: {', '.join(sorted(set(df['human_model'])))}; "
          f"{len(df)} all-human scenarios")
    print(df.assign(waves_per_h=per_h, shortfall=short, shortfall_drawn=short_drawn)[
        ["scenario_id", "demanded", "inserted", "shortfall", "shortfall_drawn", "waves_per_h",
         "congested_regions_400m", "wave_speed_kmh_mean", "wave_duration_s_mean",
         "congested_share", "speed_sd_mps", "human_mean_abs_accel_mps2",
         "human_mean_abs_accel_1hz_mps2", "human_hard_brake_share",
         "human_emergency_brake_vehicles", "human_alert_steps", "human_guard_steps",
         "human_guard_vehicles", "collisions"]].to_string(index=False, float_format="%.4g"))
    top = df["flow_vph"] == 2000.0
    for name, m in (("2000 veh/h", top), ("1000 veh/h and below", df["flow_vph"] <= 1000.0),
                    ("1500 veh/h and below", df["flow_vph"] <= 1500.0)):
        if not m.any():
            print(f"----  targets at {name}: NOT MEASURED (no such run in the folder)")
    if top.any():
        w = per_h[top]
        oks.append(_line("waves at 2000 veh/h >= 3 per hour", bool((w >= WAVES_PER_H_AT_2000).all()),
                         " / ".join(f"{x:.0f}" for x in w)))
        c = df.loc[top, "congested_share"]
        oks.append(_line("samples below 10 m/s at 2000 veh/h >= 0.5 %",
                         bool((c >= CONGESTED_SHARE_AT_2000).all()),
                         " / ".join(f"{100 * x:.2f} %" for x in c)))
        s = short[top]
        lo, hi = SHORTFALL_AT_2000
        oks.append(_line("supported flow at 2000 veh/h 2-8 % below the input flow",
                         bool(((s >= lo) & (s <= hi)).all()),
                         " / ".join(f"{100 * x:.1f} %" for x in s)))
        print("INFO  below the demand each seed drew: "
              + " / ".join(f"{100 * x:.1f} % of {d:.0f}" for x, d in
                           zip(short_drawn[top], df.loc[top, "demanded"])))
    low = df["flow_vph"] <= 1000.0
    if low.any():
        oks.append(_line("no waves at 1000 veh/h and below", bool((df.loc[low, "waves"] == 0).all()),
                         f"{int(df.loc[low, 'waves'].sum())} waves in {int(low.sum())} runs"))
    enter = df["flow_vph"] <= 1500.0
    if enter.any():
        s = short_drawn[enter]
        oks.append(_line("all demand enters at 1500 veh/h and below",
                         bool((s <= ENTRY_TOLERANCE).all()), f"largest shortfall {100 * s.max():.2f} %"))
    if "human_mean_abs_accel_mps2" in df:
        act = df.loc[top, "human_mean_abs_accel_mps2"]
        if top.any():
            oks.append(_line(f"mean |a| at v >= 10 m/s at 2000 veh/h <= {MEAN_ABS_ACCEL_MAX_MPS2} m/s^2",
                             bool((act <= MEAN_ABS_ACCEL_MAX_MPS2).all()),
                             " / ".join(f"{x:.2f}" for x in act)))
    hb = df["human_hard_brake_share"]
    oks.append(_line("at most 1 % of human vehicles brake harder than 6 m/s^2",
                     bool((hb <= HARD_BRAKE_SHARE_MAX).all()), f"largest {100 * hb.max():.2f} %"))
    print(f"INFO  emergency braking (> 8.5 m/s^2): {int(df['human_emergency_brake_vehicles'].sum())} "
          f"vehicles; emergency guard acted on {int(df['human_guard_steps'].sum())} steps "
          f"({int(df['human_guard_vehicles'].sum())} vehicles) in {len(df)} runs")
    oks.append(_line("0 collisions", bool((df["collisions"] == 0).all()),
                     f"{int(df['collisions'].sum())} in {len(df)} runs"))
    return all(oks)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workflow", default="workflows/calibration.toml")
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--no-run", action="store_true", help="only read a finished run")
    ap.add_argument("--workers", type=int, default=None)
    a = ap.parse_args()
    wf = load_workflow(a.workflow, a.sets)
    out = Path(a.out or wf.study.out)
    if not a.no_run:
        run_traffic(wf, out, workers=a.workers)
    ok = report(with_activity(collect_scenarios(out), out, wf))
    print("calibration:", "ALL PASS" if ok else "NOT MET")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
