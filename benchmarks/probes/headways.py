ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys, numpy as np, pandas as pd
sys.path.insert(0, str(ROOT))
from pipeline import catalog
from pipeline.traffic.metrics import window_mask
# arguments: OUT_DIR:SCENARIO_ID ... (the folders of docs/calibration.md were
# /work/runs/before-col2000:f2000_p000_s1_human,
# /work/runs/before-col2000/normalisation:f2000_p030_s1_mpc_v24.587, and the same for
# waves2-human2000 and waves2-col2000/normalisation)
for out, sid in (a.rsplit(":", 1) for a in sys.argv[1:]):
    sc = pd.read_parquet(f"{out}/scenarios/{sid}.parquet").iloc[0]
    t = catalog.trajectories.read_partition(out, sid, columns=["vehicle_id", "time_s", "position_m", "speed_mps", "gap_m", "driver"])
    m = window_mask(t, 500, 3150, sc.warmup_end_s, sc.warmup_end_s + sc.duration_s) & (t.speed_mps.to_numpy() > 10) & (t.gap_m.to_numpy() < 150)
    d = t[m]
    th = (d.gap_m + 5.0) / d.speed_mps
    res = {drv: (round(float(np.median(th[d.driver == drv])), 2), round(float(d.gap_m[d.driver == drv].median()), 1), round(float(d.speed_mps[d.driver == drv].mean()), 2)) for drv in ("human", "cav") if (d.driver == drv).any()}
    print(out.split("/")[-1] if "normal" not in out else out.split("/")[-2] + "/trial", sid, "median time headway (front-front) s, median gap m, mean speed m/s:", res)
