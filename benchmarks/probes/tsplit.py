ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys, time
sys.path.insert(0, str(ROOT))
from pipeline.workflow import load_workflow
from pipeline.traffic import scenario as scn, sim
from pipeline.traffic.commanded import HumanLoop
from pipeline.traffic.human import HumanDrivers
T = {"loop": 0.0, "drivers": 0.0}
o1, o2 = HumanLoop.step, HumanDrivers.step
def s1(self, *a, **k):
    t = time.perf_counter(); r = o1(self, *a, **k); T["loop"] += time.perf_counter() - t; return r
def s2(self, *a, **k):
    t = time.perf_counter(); r = o2(self, *a, **k); T["drivers"] += time.perf_counter() - t; return r
HumanLoop.step, HumanDrivers.step = s1, s2
wf = load_workflow(str(ROOT / "workflows" / "calibration.toml"), ["study.duration_s=600", "humans.model=w99"])
sc = [s for s in scn.scenarios_of(wf) if s.flow_vph == 2000 and s.seed == 1 and s.penetration == 0][0]
t = time.perf_counter(); sim.run_scenario(wf, sc); tot = time.perf_counter() - t
print(f"total {tot:.2f} s; HumanLoop.step {T['loop']:.2f} s (of which HumanDrivers.step {T['drivers']:.2f} s)")
