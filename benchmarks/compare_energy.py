"""Are two energy-stage outputs bit-identical? Every per-vehicle energy row and the fleet table.

    python benchmarks/compare_energy.py DIR_A DIR_B

Compares ``DIR/energy/`` (all partitions, rows matched on scenario, vehicle and powertrain) and
``DIR/fleet.parquet`` column by column: strings must be equal, floats equal bit for bit
(their IEEE-754 bit patterns, so NaN equals NaN only with the same payload and 0.0 differs
from -0.0). Fingerprints are not compared (they name the code version, which differs on
purpose). Prints one line per dataset and exits 1 on any difference, naming the first one.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from pipeline import store


def _bits_equal(a: pd.Series, b: pd.Series) -> np.ndarray:
    if a.dtype.kind == "f" and b.dtype.kind == "f":
        return a.to_numpy(np.float64).view(np.int64) == b.to_numpy(np.float64).view(np.int64)
    return (a.to_numpy() == b.to_numpy()) | (a.isna().to_numpy() & b.isna().to_numpy())


def compare_frames(name: str, a: pd.DataFrame, b: pd.DataFrame, keys: list[str]) -> list[str]:
    """Differences between two tables (empty when bit-identical), rows matched on ``keys``."""
    problems = []
    if list(a.columns) != list(b.columns):
        return [f"{name}: columns differ: {list(a.columns)} vs {list(b.columns)}"]
    if len(a) != len(b):
        return [f"{name}: {len(a)} rows vs {len(b)}"]
    a = a.sort_values(keys, kind="stable").reset_index(drop=True)
    b = b.sort_values(keys, kind="stable").reset_index(drop=True)
    for c in a.columns:
        if a[c].dtype != b[c].dtype:
            problems.append(f"{name}.{c}: dtype {a[c].dtype} vs {b[c].dtype}")
            continue
        same = _bits_equal(a[c], b[c])
        if not same.all():
            i = int(np.argmin(same))
            where = ", ".join(f"{k}={a.at[i, k]}" for k in keys)
            problems.append(f"{name}.{c}: {int((~same).sum())} of {len(same)} values differ, "
                            f"first at {where}: {a.at[i, c]!r} vs {b.at[i, c]!r}")
    return problems


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    dir_a, dir_b = Path(sys.argv[1]), Path(sys.argv[2])
    problems = []
    ea = store.read_dataset(dir_a, "energy")
    eb = store.read_dataset(dir_b, "energy")
    keys = ["scenario_id", "vehicle_id", "powertrain"]
    p = compare_frames("energy", ea, eb, keys)
    print(f"energy: {len(ea)} rows x {ea.shape[1]} columns: "
          f"{'bit-identical' if not p else 'DIFFERENT'}")
    problems += p
    fa = pq.read_table(dir_a / "fleet.parquet").to_pandas()
    fb = pq.read_table(dir_b / "fleet.parquet").to_pandas()
    fkeys = [k for k in ("scenario_id", "powertrain") if k in fa.columns]
    p = compare_frames("fleet", fa, fb, fkeys)
    print(f"fleet: {len(fa)} rows x {fa.shape[1]} columns: "
          f"{'bit-identical' if not p else 'DIFFERENT'}")
    problems += p
    for line in problems[:20]:
        print("  " + line)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
