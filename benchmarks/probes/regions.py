"""List the congested regions >= 400 m of the 2000 veh/h runs of a calibration folder."""
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys
sys.path.insert(0, str(ROOT))
from pathlib import Path
from pipeline import catalog
from pipeline.workflow import load_workflow
from pipeline.traffic.stage import collect_scenarios
from pipeline.traffic.metrics import speed_cells, congested_regions
out = Path(sys.argv[1])
wf = load_workflow(str(ROOT / "workflows" / "calibration.toml"), ["humans.model=w99"])
df = collect_scenarios(out)
x_in, x_out = wf.road.boundary_m, wf.road.length_m - wf.road.boundary_m
for r in df[df.flow_vph == 2000].itertuples():
    traj = catalog.trajectories.read_partition(out, r.scenario_id, columns=["vehicle_id", "time_s", "position_m", "speed_mps"])
    t0 = r.warmup_end_s
    regs = [g for g in congested_regions(*speed_cells(traj, x_in, x_out, t0, t0 + r.duration_s)) if g.span_m >= 400]
    print(r.scenario_id, " ".join(f"[{g.t_start_s-t0:.0f}s {g.t_end_s-g.t_start_s:.0f}s {g.span_m:.0f}m {g.upstream_speed_kmh:.0f}{'*' if g.is_wave else ''}]" for g in regs))
