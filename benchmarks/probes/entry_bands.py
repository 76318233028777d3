"""Where the road is slow: share of samples below 10 m/s and median speed per 500 m band of the road."""
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys
sys.path.insert(0, str(ROOT))
from pathlib import Path
import numpy as np
from pipeline import catalog
from pipeline.traffic.stage import collect_scenarios
out = Path(sys.argv[1])
df = collect_scenarios(out)
for r in df[df.flow_vph == 2000].itertuples():
    t = catalog.trajectories.read_partition(out, r.scenario_id, columns=["time_s", "position_m", "speed_mps", "gap_m"])
    x = t.position_m.to_numpy(); v = t.speed_mps.to_numpy(); g = t.gap_m.to_numpy()
    bands = np.arange(0, x.max() + 500, 500)
    s = []
    for lo in bands[:-1]:
        m = (x >= lo) & (x < lo + 500)
        s.append(f"{(v[m] < 10).mean()*100:4.1f}/{np.median(v[m]):4.1f}")
    print(r.scenario_id, "slow%/median v by 500 m:", " ".join(s))
