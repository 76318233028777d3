"""Before / after table of issue 18 point 4: two study folders of the same column.

Usage: python benchmarks/compare_baselines.py [--table | --before-after] BEFORE_DIR AFTER_DIR

``--table``: one markdown table per folder instead, means over the seeds stored: all-human
energy per powertrain, and per controller and penetration the supported flow, the travel-time
change, how many seeds normalised, fleet savings and CAV-over-human per powertrain.
``--before-after``: the two folders in one table (docs/calibration.md, "The study against the
calibrated baseline").

Prints, per folder: the all-human scenario's traffic state (waves, samples below 10 m/s,
supported flow), all-human fuel / electricity per powertrain, and per CAV point the savings,
CAV-over-human improvement, supported flux and normalisation convergence, from
``scenarios.parquet``, ``fleet.parquet`` and ``normalisation.parquet`` (missing files: said so).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd


def _read(d: Path, name: str) -> pd.DataFrame | None:
    p = d / name
    return pd.read_parquet(p) if p.exists() else None


def show(d: Path) -> None:
    print(f"== {d}")
    sc, fl, no = _read(d, "scenarios.parquet"), _read(d, "fleet.parquet"), _read(d, "normalisation.parquet")
    if sc is None:
        print("no scenarios.parquet yet")
        return
    cols = [c for c in ("scenario_id", "human_model", "demanded", "inserted", "supported_flow_vph",
                        "waves", "congested_share", "speed_sd_mps", "human_hard_brake_share",
                        "collisions", "sumo_interventions") if c in sc]
    print(sc.sort_values("scenario_id")[cols].to_string(index=False, float_format="%.4g"))
    if fl is None:
        print("no fleet.parquet yet (energy stage not finished)")
    else:
        h = fl[fl["penetration"] == 0.0]
        print("all-human per powertrain:")
        print(h[["powertrain", "fuel_l_per_100km_all", "electricity_kwh_per_100km_all",
                 "energy_mj_per_km_all"]].to_string(index=False, float_format="%.4g"))
        c = fl[fl["penetration"] > 0.0].sort_values(["cav_controller", "penetration", "powertrain"])
        print(c[["cav_controller", "penetration", "powertrain", "savings_pct_all",
                 "savings_pct_human", "cav_improvement_pct"]].to_string(index=False,
                                                                       float_format="%.3g"))
    if no is None:
        print("no normalisation.parquet yet")
    else:
        print(no.sort_values(["cav_controller", "penetration"])[
            ["cav_controller", "penetration", "cav_max_speed_mps", "travel_time_change",
             "iterations", "converged", "note"]].to_string(index=False, float_format="%.4g"))


def points(d: Path) -> dict[tuple[str, float], list[str]] | None:
    """Per (controller, penetration) the table's cells, means over the seeds stored: supported
    flow, travel-time change, seeds normalised, savings and CAV-over-human per powertrain.
    Prints the folder's all-human line first; None if the folder lacks its tables."""
    sc, fl, no = _read(d, "scenarios.parquet"), _read(d, "fleet.parquet"), _read(d, "normalisation.parquet")
    if sc is None or fl is None:
        print(f"== {d}: scenarios.parquet or fleet.parquet missing")
        return None
    seeds = sorted(set(sc["seed"]))
    model = ", ".join(sorted(set(sc["human_model"]))) if "human_model" in sc else "no human_model column"
    print(f"== {d} ({model}; seeds {seeds})")
    h = fl[fl["penetration"] == 0.0].groupby("powertrain")[["energy_mj_per_km_all"]].mean()
    hs = sc[sc["penetration"] == 0.0]
    waves = " / ".join(str(int(w)) for w in hs.sort_values("seed")["waves"]) if "waves" in hs else "-"
    slow = 100 * hs["congested_share"].mean() if "congested_share" in hs else float("nan")
    print(f"all-human: supported {hs['supported_flow_vph'].mean():.0f} veh/h, waves {waves}, "
          f"samples < 10 m/s {slow:.2f} %; " + "; ".join(
              f"{pt} {r.energy_mj_per_km_all:.3f} MJ/km" for pt, r in h.iterrows()))
    key = ["cav_controller", "penetration"]
    sup = sc[sc["penetration"] > 0].groupby(key)["supported_flow_vph"].mean()
    f = fl[fl["penetration"] > 0].pivot_table(index=key, columns="powertrain",
                                              values=["savings_pct_all", "cav_improvement_pct"])
    out = {}
    for (ctl, pen), r in f.iterrows():
        n = no[(no["cav_controller"] == ctl) & (no["penetration"] == pen)] if no is not None else None
        have = n is not None and len(n) > 0
        out[(ctl, pen)] = [
            f"{sup.get((ctl, pen), float('nan')):.0f}",
            f"{100 * n['travel_time_change'].mean():+.1f} %" if have else "-",
            f"{int(n['converged'].sum())} of {len(n)}" if have else "-",
            " / ".join(f"{r[('savings_pct_all', pt)]:.1f}" for pt in ("cv", "ev", "hev")) + " %",
            " / ".join(f"{r[('cav_improvement_pct', pt)]:.1f}" for pt in ("cv", "ev", "hev")) + " %"]
    return out


def table(d: Path) -> None:
    rows = points(d)
    if rows is None:
        return
    print("| controller | CAVs | supported (veh/h) | travel time vs all-human | normalised | "
          "savings CV / EV / HEV | CAV over human CV / EV / HEV |\n|---|---|---|---|---|---|---|")
    for (ctl, pen), c in rows.items():
        print(f"| {ctl} | {100 * pen:.0f} % | " + " | ".join(c) + " |")


def before_after(before: Path, after: Path) -> None:
    """One table of both folders: MPC at every penetration, ACC and CACC at 10/30/70/100 %."""
    b, a = points(before), points(after)
    if b is None or a is None:
        return
    print("| controller | CAVs | supported (veh/h) before → after | travel time vs all-human, "
          "normalised: before → after | fleet savings CV / EV / HEV: before → after | CAV over "
          "human CV / EV / HEV: before → after |\n|---|---|---|---|---|---|")
    for ctl, pen in sorted(a, key=lambda k: (["mpc", "acc", "cacc"].index(k[0]), k[1])):
        if ctl != "mpc" and round(100 * pen) not in (10, 30, 70, 100):
            continue
        x, y = b.get((ctl, pen), ["-"] * 5), a[(ctl, pen)]
        print(f"| {ctl} | {100 * pen:.0f} % | {x[0]} → {y[0]} | {x[1]} ({x[2]}) → {y[1]} ({y[2]}) "
              f"| {x[3]} → {y[3]} | {x[4]} → {y[4]} |")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    if "--before-after" in sys.argv:
        before_after(Path(args[0]), Path(args[1]))
    else:
        for arg in args:
            (table if "--table" in sys.argv else show)(Path(arg))
