ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys, tempfile, pathlib
sys.path.insert(0, str(ROOT))
import numpy as np, libsumo as traci
from pipeline.traffic import scenario as scn
d = pathlib.Path(tempfile.mkdtemp())
(d / "n.net.xml").write_text(scn.network_xml(20000.0, 30.0))
vt = '<vType id="t" carFollowModel="W99" length="4.59" minGap="1.5" maxSpeed="30"/>'
(d / "r.rou.xml").write_text(f'<routes>{vt}<route id="r" edges="{scn.EDGE_ID}"/><vehicle id="a" type="t" route="r" depart="0" departSpeed="20" departPos="100"/><vehicle id="b" type="t" route="r" depart="0" departSpeed="20" departPos="10000"/></routes>')
traci.start(["sumo", "-n", str(d / "n.net.xml"), "-r", str(d / "r.rou.xml"), "--step-length", "0.1", "--step-method.ballistic", "true", "--no-step-log", "true"])
traci.simulationStep()
V = traci.vehicle
for v in "ab": V.setSpeedMode(v, 0)
acc = [0.25]*20 + [-0.25]*15 + [1.3]*10
out = {"a": [], "b": []}
for s, a in enumerate(acc):
    V.setAcceleration("a", a, 0.1)                 # every step
    if s == 0 or acc[s-1] != a:
        V.setAcceleration("b", a, 1e6)             # only on change, "until further notice"
    traci.simulationStep()
    for v in "ab":
        out[v].append((V.getSpeed(v), V.getAcceleration(v)))
traci.close()
A, B = np.array(out["a"]), np.array(out["b"])
print("max |speed a - b|", np.abs(A[:,0]-B[:,0]).max(), " max |acc_b - cmd|", np.abs(B[:,1]-np.array(acc)).max(), " max |acc_a - cmd|", np.abs(A[:,1]-np.array(acc)).max())
print(A[18:23]); print(B[18:23])
