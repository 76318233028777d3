"""The calibration page's table (docs/calibration.md, "Result") from finished calibration folders:
python benchmarks/probes/calibration_table.py DIR [DIR ...] (run from the checkout)."""
import sys
from pathlib import Path
sys.path.insert(0, "benchmarks")
import bench_calibration as bc
from pipeline.workflow import load_workflow
from pipeline.traffic.stage import collect_scenarios
wf = load_workflow("workflows/calibration.toml", [])
for out in sys.argv[1:]:
    df = bc.with_activity(collect_scenarios(Path(out)), Path(out), wf).sort_values(["flow_vph", "seed"])
    for r in df.itertuples():
        inp = r.flow_vph * r.duration_s / 3600
        f = lambda x, fmt: "-" if x != x else format(x, fmt)
        print(f"| {r.flow_vph:.0f} | {r.seed} | {r.demanded} / {r.inserted} ({100*max(0,1-r.inserted/r.demanded):.1f} %) | {100*(1-r.inserted/inp):.1f} % | {r.waves * 3600 / r.duration_s:.0f} | {r.congested_regions_400m} | {f(r.wave_speed_kmh_mean, '.1f')} | {f(r.wave_duration_s_mean, '.0f')} | {100*r.congested_share:.2f} % | {r.speed_sd_mps:.2f} | {r.human_mean_abs_accel_mps2:.2f} / {r.human_mean_abs_accel_1hz_mps2:.2f} | {100*r.human_hard_brake_share:.1f} % | {r.human_guard_steps} | {r.collisions} |")
