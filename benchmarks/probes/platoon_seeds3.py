"""Platoon of tests/integration/test_waves.py, model draws seeds 1-3, with overrides."""
import numpy as np
from scipy.stats import theilslopes

from _platoon import OVERRIDES, run, tw

L = 4.59
out = []
for seed in (1, 2, 3):
    ts, xs, vs = run(seed)
    drop, tgo, xgo = tw._disturbance(ts, xs, vs)
    ok = ~np.isnan(tgo)
    if ok.sum() < 3:
        out.append(f"s{seed}: {ok.sum()} stopped, min v {vs[:,1:].min():.1f}"); continue
    ts_kmh = -theilslopes(xgo[ok], tgo[ok])[0] * 3.6
    j = np.flatnonzero(ok); j = j[j > 0]; j = j[ok[j - 1]]
    lag = tgo[j] - tgo[j - 1]
    gaps = [np.median((xs[:, i - 1] - L - xs[:, i])[vs[:, i] < 0.5]) for i in range(1, xs.shape[1]) if (vs[:, i] < 0.5).any()]
    out.append(f"s{seed}: fit {tw._front_speed_kmh(ts, xs, vs):.1f} TS {ts_kmh:.1f} km/h lag {np.median(lag):.2f} s stopped {ok.sum()} standgap {np.median(gaps) if gaps else np.nan:.1f} m")
print(" ".join(OVERRIDES), "|", " ; ".join(out))
