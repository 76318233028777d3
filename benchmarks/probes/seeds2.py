"""The platoon of tests/integration/test_waves.py over five seeds of the model's draws (the
test's SEED), at the test's settings: jam-front fits, departure lags."""
import numpy as np
from scipy.stats import theilslopes

from _platoon import run, tw

L = 4.59
for seed in (1, 2, 3, 4, 5):
    ts, xs, vs = run(seed)
    drop, tgo, xgo = tw._disturbance(ts, xs, vs)
    ok = ~np.isnan(tgo)
    ts_kmh = -theilslopes(xgo[ok], tgo[ok])[0] * 3.6
    j = np.flatnonzero(ok); j = j[j > 0]; j = j[ok[j - 1]]
    lag = tgo[j] - tgo[j - 1]
    print(f"seed {seed}: fit {tw._front_speed_kmh(ts, xs, vs):.1f}, Theil-Sen {ts_kmh:.1f} km/h, median lag {np.median(lag):.2f} s, restarts before the leader {(lag < 0).sum()}")
