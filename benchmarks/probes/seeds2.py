ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import sys, pathlib, tempfile
import numpy as np
sys.path.insert(0, str(ROOT)); sys.path.insert(0, str(ROOT / "tests" / "integration"))
import test_waves as tw
from scipy.stats import theilslopes
orig = tw.load_workflow
over = sys.argv[1:]
tw.load_workflow = lambda p, o: orig(p, list(o) + over)
L = 4.59
for seed in (1, 2, 3, 4, 5):
    tw.SEED = seed
    ts, xs, vs = tw._platoon(pathlib.Path(tempfile.mkdtemp()), "w99")
    drop, tgo, xgo = tw._disturbance(ts, xs, vs)
    ok = ~np.isnan(tgo)
    ts_kmh = -theilslopes(xgo[ok], tgo[ok])[0] * 3.6
    j = np.flatnonzero(ok); j = j[j > 0]; j = j[ok[j - 1]]
    lag = tgo[j] - tgo[j - 1]
    print(f"seed {seed}: fit {tw._front_speed_kmh(ts, xs, vs):.1f}, Theil-Sen {ts_kmh:.1f} km/h, median lag {np.median(lag):.2f} s, restarts before the leader {(lag < 0).sum()}")
