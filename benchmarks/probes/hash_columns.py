"""Hash every column of a 120 s w99 all-human run at 2000 veh/h, seed 1 (bit-identity check)."""
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys, hashlib
sys.path.insert(0, str(ROOT))
import numpy as np
from pipeline.workflow import load_workflow
from pipeline.traffic import scenario as scn, sim
wf = load_workflow(str(ROOT / "workflows" / "calibration.toml"),
                   ["study.duration_s=120", "humans.model=w99"] + sys.argv[1:])
sc = [s for s in scn.scenarios_of(wf) if s.flow_vph == 2000 and s.seed == 1 and s.penetration == 0][0]
res = sim.run_scenario(wf, sc)
df = res.trajectory.to_pandas()
print("collisions", res.collisions, "guard", getattr(res, "human_guard_steps", None))
print("rows", len(df))
for c in df.columns:
    a = df[c].to_numpy()
    h = hashlib.sha256(np.ascontiguousarray(a).tobytes() if a.dtype != object else "|".join(map(str, a)).encode()).hexdigest()[:16]
    print(c, h)
