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
    t = catalog.trajectories.read_partition(out, r.scenario_id, columns=["time_s", "speed_mps", "gap_m"])
    v = t.speed_mps.to_numpy(); g = t.gap_m.to_numpy()
    for lo, hi in ((0, 0.5), (0.5, 2), (2, 5), (5, 10)):
        m = (v >= lo) & (v < hi) & np.isfinite(g)
        if m.any():
            q = np.percentile(g[m], [10, 50, 90])
            print(f"{r.scenario_id} v {lo}-{hi}: n {m.sum():7d} gap p10/50/90 {q[0]:.1f} / {q[1]:.1f} / {q[2]:.1f} m")
