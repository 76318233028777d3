"""The platoon of tests/integration/test_waves.py under the default human model, the model's
draws of seeds 1-3, and under sumo-w99: how much the leader's 10 m/s dip grows down the 40
drivers, and how many stop. Usage: python benchmarks/probes/platoon_growth.py [KEY=VALUE ...]"""
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository
import pathlib
import sys
import tempfile

import numpy as np

sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "integration"))
import test_waves as tw  # noqa: E402

over = sys.argv[1:]
for model, seeds in (("w99", (1, 2, 3)), ("sumo-w99", (1,))):
    cells = []
    for seed in seeds:
        tw.SEED = seed
        ts, xs, vs = tw._platoon(pathlib.Path(tempfile.mkdtemp()), model, over)
        drop, t_go, _ = tw._disturbance(ts, xs, vs)
        cells.append(f"seed {seed}: dip {drop[0]:.1f} -> last ten {np.median(drop[-10:]):.1f} "
                     f"m/s (median), {int((~np.isnan(t_go)).sum())} stopped")
    print(model, " ".join(over), "|", " ; ".join(cells))
