"""Diagnostic of the real-SUMO platoon test (tests/integration/test_waves.py) with overrides."""
import numpy as np

from _platoon import run, tw

ts, xs, vs = run(tw.SEED)
drop, tgo, xgo = tw._disturbance(ts, xs, vs)
print("front km/h (test):", tw._front_speed_kmh(ts, xs, vs))
L = 4.59
N = xs.shape[1]
print(" j  vmin  tmin  gap@min  stand<0.5(s) slow<2(s)  tgo   lag_go  gap@go-1s")
prev = np.nan
for j in range(1, N):
    gap = xs[:, j - 1] - L - xs[:, j]
    i = np.argmin(vs[:, j])
    stand = (vs[:, j] < 0.5).sum() * 0.1
    slow = (vs[:, j] < 2.0).sum() * 0.1
    ig = np.searchsorted(ts, tgo[j] - 1.0) if not np.isnan(tgo[j]) else 0
    print(f"{j:2d} {vs[i,j]:5.2f} {ts[i]:6.1f} {gap[i]:6.2f} {stand:6.1f} {slow:6.1f} {tgo[j]:7.1f} {tgo[j]-tgo[j-1]:6.2f} {gap[ig]:6.2f}")
ok = ~np.isnan(tgo)
lags = np.diff(tgo[ok]); 
gaps = [(xs[:, j - 1] - L - xs[:, j])[np.searchsorted(ts, tgo[j - 1]) - 5] for j in np.flatnonzero(ok) if j > 0 and ok[j - 1]]
print(f"median lag {np.median(lags):.2f} s, median gap 0.5 s before the leader's restart {np.median(gaps):.2f} m, n stopped {ok.sum()}")
ok = ~np.isnan(tgo)
# spacing at stop
