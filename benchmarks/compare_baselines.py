"""Before / after table of issue 18 point 4: two study folders of the same column.

Usage: python benchmarks/compare_baselines.py [--table] BEFORE_DIR AFTER_DIR

``--table``: one markdown table per folder instead, means over the seeds stored: all-human
energy per powertrain, and per controller and penetration the supported flow, the travel-time
change, how many seeds normalised, fleet savings and CAV-over-human per powertrain.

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


def table(d: Path) -> None:
    sc, fl, no = _read(d, "scenarios.parquet"), _read(d, "fleet.parquet"), _read(d, "normalisation.parquet")
    if sc is None or fl is None:
        print(f"== {d}: scenarios.parquet or fleet.parquet missing")
        return
    seeds = sorted(set(sc["seed"]))
    model = ", ".join(sorted(set(sc["human_model"]))) if "human_model" in sc else "no human_model column"
    print(f"== {d} ({model}; seeds {seeds})")
    h = fl[fl["penetration"] == 0.0].groupby("powertrain")[
        ["energy_mj_per_km_all", "fuel_l_per_100km_all", "electricity_kwh_per_100km_all"]].mean()
    hs = sc[sc["penetration"] == 0.0]
    print(f"all-human: supported {hs['supported_flow_vph'].mean():.0f} veh/h, waves "
          f"{' / '.join(str(int(w)) for w in hs.sort_values('seed')['waves']) if 'waves' in hs else '-'}, samples < 10 m/s "
          f"{100 * hs['congested_share'].mean() if 'congested_share' in hs else float('nan'):.2f} %; " + "; ".join(
              f"{pt} {r.energy_mj_per_km_all:.3f} MJ/km" for pt, r in h.iterrows()))
    key = ["cav_controller", "penetration"]
    sup = sc[sc["penetration"] > 0].groupby(key)["supported_flow_vph"].mean()
    f = fl[fl["penetration"] > 0].pivot_table(index=key, columns="powertrain",
                                              values=["savings_pct_all", "cav_improvement_pct"])
    rows = ["| controller | CAVs | supported (veh/h) | travel time vs all-human | normalised | "
            "savings CV / EV / HEV | CAV over human CV / EV / HEV |", "|---|---|---|---|---|---|---|"]
    for (ctl, pen), r in f.iterrows():
        n = no[(no["cav_controller"] == ctl) & (no["penetration"] == pen)] if no is not None else None
        tt = (f"{100 * n['travel_time_change'].mean():+.1f} %" if n is not None and len(n) else "-")
        conv = f"{int(n['converged'].sum())} of {len(n)}" if n is not None and len(n) else "-"
        sv = " / ".join(f"{r[('savings_pct_all', pt)]:.1f}" for pt in ("cv", "ev", "hev"))
        ci = " / ".join(f"{r[('cav_improvement_pct', pt)]:.1f}" for pt in ("cv", "ev", "hev"))
        rows.append(f"| {ctl} | {100 * pen:.0f} % | {sup.get((ctl, pen), float('nan')):.0f} | {tt} "
                    f"| {conv} | {sv} % | {ci} % |")
    print("\n".join(rows))


if __name__ == "__main__":
    args = sys.argv[1:]
    fn = table if "--table" in args else show
    for arg in args:
        if arg != "--table":
            fn(Path(arg))
