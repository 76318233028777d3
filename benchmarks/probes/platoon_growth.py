"""The platoon of tests/integration/test_waves.py under the default human model, the model's
draws of seeds 1-3, and under sumo-w99: how much the leader's 10 m/s dip grows down the 40
drivers, and how many stop. Usage: python benchmarks/probes/platoon_growth.py [KEY=VALUE ...]"""
import sys

import numpy as np

from _platoon import run, tw

over = sys.argv[1:]
for model, seeds in (("w99", (1, 2, 3)), ("sumo-w99", (1,))):
    cells = []
    for seed in seeds:
        ts, xs, vs = run(seed, model, over)  # the defaults, not the test's share 1
        drop, t_go, _ = tw._disturbance(ts, xs, vs)
        cells.append(f"seed {seed}: dip {drop[0]:.1f} -> last ten {np.median(drop[-10:]):.1f} "
                     f"m/s (median), {int((~np.isnan(t_go)).sum())} stopped")
    print(model, " ".join(over), "|", " ; ".join(cells))
