"""Probe: one all-human run, acceleration activity by regime. Usage: probe.py FLOW SEED DUR KEY=VAL..."""
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys, time, numpy as np, pandas as pd
sys.path.insert(0, str(ROOT))
from pipeline.workflow import load_workflow
from pipeline.traffic import scenario as scn
from pipeline.traffic import sim
from pipeline.traffic.human import HumanDrivers
from pipeline.traffic.metrics import scenario_row, window_mask

flow, seed, dur = float(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
sets = [f"study.duration_s={dur}"] + sys.argv[4:]
wf = load_workflow(str(ROOT / "workflows" / "calibration.toml"), sets)
REG = []
orig = HumanDrivers.step
def step(self, k, *a):
    acc, reg, guard = orig(self, k, *a)
    REG.append((np.asarray(k).copy(), reg.copy(), guard.copy(), acc.copy()))
    return acc, reg, guard
HumanDrivers.step = step
sc = [s for s in scn.scenarios_of(wf) if s.flow_vph == flow and s.seed == seed and s.penetration == 0][0]
t = time.perf_counter()
run = sim.run_scenario(wf, sc)
wall = time.perf_counter() - t
traj = run.trajectory.to_pandas()
row = scenario_row(run, traj, wf)
x_in, x_out = wf.road.boundary_m, wf.road.length_m - wf.road.boundary_m
t0 = run.warmup_end_s; t1 = t0 + dur
m = window_mask(traj, x_in, x_out, t0, t1)
a = traj["accel_mps2"].to_numpy()[m]; v = traj["speed_mps"].to_numpy()[m]; g = traj["gap_m"].to_numpy()[m]
hw = (g + 0) / np.maximum(v, 0.1)
f = (hw > 1.5) & (hw < 3) & (v > 10)
print(f"model={wf.humans.model} sets={sys.argv[4:]} wall={wall:.1f}s")
print(f"dem/ins {row['demanded']}/{row['inserted']} short {100*(1-row['inserted']/row['demanded']):.1f}% waves {row['waves']} cong {100*row['congested_share']:.2f}% sd {row['speed_sd_mps']:.2f} hard {100*row['human_hard_brake_share']:.2f}% emerg {row['human_emergency_brake_vehicles']} alert {row['human_alert_steps']} guard {row['human_guard_steps']} coll {row['collisions']}")
print(f"mean|a| {np.abs(a).mean():.3f}  v>=10 {np.abs(a[v>=10]).mean():.3f}  sd(a) hw1.5-3 {a[f].std():.3f} mean|a| hw1.5-3 {np.abs(a[f]).mean():.3f}  mean v {v.mean():.2f}")
if REG:
    K = np.concatenate([r[0] for r in REG]); R = np.concatenate([r[1] for r in REG]); G = np.concatenate([r[2] for r in REG]); A = np.concatenate([r[3] for r in REG])
    for code, name in enumerate(["free","A","B","f","w"]):
        s = R == code
        print(f"  regime {name}: share {100*s.mean():5.1f}%  mean|a| {np.abs(A[s]).mean() if s.any() else 0:.3f}  share a>0.5 {100*(A[s]>0.5).mean() if s.any() else 0:.1f}% a<-0.5 {100*(A[s]<-0.5).mean() if s.any() else 0:.1f}%")
    print(f"  guard1 {100*(G==1).mean():.2f}% mean|a| {np.abs(A[G==1]).mean():.3f}")
