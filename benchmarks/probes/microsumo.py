ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys, time, tempfile, pathlib
sys.path.insert(0, str(ROOT))
import numpy as np, libsumo as traci
from pipeline.traffic import scenario as scn
d = pathlib.Path(tempfile.mkdtemp())
(d / "n.net.xml").write_text(scn.network_xml(20000.0, 30.0))
N = 150
vt = '<vType id="t" carFollowModel="W99" length="4.59" minGap="1.5" maxSpeed="30"/>'
vs = "\n".join(f'<vehicle id="v{i}" type="t" route="r" depart="0" departSpeed="20" departPos="{15000 - i*40}"/>' for i in range(N))
(d / "r.rou.xml").write_text(f'<routes>{vt}<route id="r" edges="{scn.EDGE_ID}"/>{vs}</routes>')
for mode in sys.argv[1:]:
    traci.start(["sumo", "-n", str(d / "n.net.xml"), "-r", str(d / "r.rou.xml"), "--step-length", "0.1", "--step-method.ballistic", "true", "--no-step-log", "true", "--no-warnings", "true"])
    traci.simulationStep()
    ids = list(traci.vehicle.getIDList())
    if mode != "none":
        for v in ids: traci.vehicle.setSpeedMode(v, 0)
    ts = tc = 0.0
    for s in range(2000):
        t0 = time.perf_counter()
        if mode == "acc":
            for v in ids: traci.vehicle.setAcceleration(v, 0.01, 0.1)
        elif mode == "speed":
            for v in ids: traci.vehicle.setSpeed(v, traci.vehicle.getSpeed(v) + 0.001)
        t1 = time.perf_counter()
        traci.simulationStep()
        t2 = time.perf_counter()
        tc += t1 - t0; ts += t2 - t1
    traci.close()
    print(f"{mode}: commands {tc*1e3/2000:.3f} ms/step, simulationStep {ts*1e3/2000:.3f} ms/step ({N} veh)")
