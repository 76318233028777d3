"""Why mixed traffic supports less flow than all-human at low CAV shares (issue 18.4): the
flow of a column run decomposed by who follows whom.

Arguments: a column folder (a study's output, e.g. the 2000 veh/h column of docs/calibration.md)
and optionally ``--seeds 1,2,3`` and ``--controllers mpc,acc,cacc``. Or ``--runs OUT:SCENARIO
...`` (any run, e.g. the normalisation trials in ``OUT/normalisation``): per run its supported
flow and mean speed, per pair class the median and the distance-weighted mean time headway in
the control volume, and the share of the humans' (HH) distance driven at gaps over 60 m.

For each scenario and road region (the entry, ``0 .. road.boundary_m``, and the control volume),
over the measurement window and every vehicle-sample with a leader: Edie's flow is mean speed
over mean spacing (front to front, gap plus the vehicle length), q = v / S; equivalently
1 / q = sum_k u_k h_k, with h_k = S_k / v_k the distance-weighted time headway of the pair class
k (follower-leader: human-human HH, human behind CAV HC, CAV behind human CH, CAV-CAV CC) and
u_k its share of the distance driven. Against the all-human reference's headway h_ref, class k
adds u_k (h_k - h_ref) to 1 / q: the printed columns are those terms turned into veh/h at the
reference flow (negative = the class costs flow), so they add up to the predicted change.

Samples whose leader is more than ``--max-gap`` (150 m) away are left out: their spacing is
not set by anyone's gap policy.
"""

from __future__ import annotations

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]  # the repository

import argparse
import sys

import numpy as np
import pandas as pd

sys.path.insert(0, str(ROOT))
from pipeline import catalog  # noqa: E402
from pipeline.quantities import VEHICLE_LENGTH_M  # noqa: E402

CLASSES = ("HH", "HC", "CH", "CC")


def classes_of(out: str, sid: str, road_m: float, boundary_m: float, t0: float, t1: float,
               max_gap_m: float) -> dict[str, dict[str, tuple[float, float, float]]]:
    """{region: {class: (distance share, time headway s, sample count)}}."""
    d = _samples(out, sid, t0, t1, max_gap_m)
    pos, spacing, speed = d.position_m.to_numpy(), d.spacing_m.to_numpy(), d.speed_mps.to_numpy()
    cls = d.cls.to_numpy()
    out_d = {}
    for region, m in (("entry", pos < boundary_m),
                      ("control volume", (pos >= boundary_m) & (pos <= road_m - boundary_m))):
        dist_all = speed[m].sum()
        res = {}
        for k in CLASSES:
            mk = m & (cls == k)
            if mk.sum() == 0:
                continue
            res[k] = (speed[mk].sum() / dist_all, spacing[mk].sum() / speed[mk].sum(),
                      float(mk.sum()))
        out_d[region] = res
    return out_d


def _samples(out: str, sid: str, t0: float, t1: float, max_gap_m: float) -> pd.DataFrame:
    """The window's vehicle-samples with a leader within ``max_gap_m``, with their pair class."""
    t = catalog.trajectories.read_partition(
        out, sid, columns=["vehicle_id", "time_s", "position_m", "speed_mps", "gap_m",
                           "leader_id", "driver"])
    cav_ids = set(t.loc[t.driver == "cav", "vehicle_id"].astype(str).unique())
    keep = ((t.time_s >= t0) & (t.time_s < t1) & t.leader_id.notna() & (t.gap_m <= max_gap_m)
            & (t.speed_mps > 0.5)).to_numpy()
    d = t[keep]
    follower_cav = (d.driver == "cav").to_numpy()
    leader_cav = d.leader_id.astype(str).isin(cav_ids).to_numpy()
    return pd.DataFrame({"cls": np.array(CLASSES)[2 * follower_cav + leader_cav],
                         "position_m": d.position_m.to_numpy(),
                         "spacing_m": d.gap_m.to_numpy(dtype=float) + VEHICLE_LENGTH_M,
                         "speed_mps": d.speed_mps.to_numpy(dtype=float)})


def runs(specs: list[str], road_m: float, boundary_m: float, max_gap_m: float) -> None:
    print("| run | CAV speed (m/s) | supported flow (veh/h) | mean speed (m/s) | "
          + " | ".join(f"{k}: median / mean h (s)" for k in CLASSES)
          + " | HH distance at gaps > 60 m |")
    print("|---" * (5 + len(CLASSES)) + "|")
    for out, sid in (s.rsplit(":", 1) for s in specs):
        r = pd.read_parquet(f"{out}/scenarios/{sid}.parquet").iloc[0]
        d = _samples(out, sid, r.warmup_end_s, r.warmup_end_s + r.duration_s, max_gap_m)
        d = d[(d.position_m >= boundary_m) & (d.position_m <= road_m - boundary_m)]
        cells = []
        for k in CLASSES:
            g = d[d.cls == k]
            cells.append("-" if g.empty else
                         f"{np.median(g.spacing_m / g.speed_mps):.2f} / "
                         f"{g.spacing_m.sum() / g.speed_mps.sum():.2f}")
        hh = d[d.cls == "HH"]
        far = hh.speed_mps[hh.spacing_m - VEHICLE_LENGTH_M > 60.0].sum() / hh.speed_mps.sum()
        print(f"| {sid} | {r.cav_max_speed_mps:.2f} | {r.supported_flow_vph:.0f} | "
              f"{r.mean_speed_mps:.2f} | " + " | ".join(cells) + f" | {far:.1%} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", nargs="?")
    ap.add_argument("--runs", nargs="+", default=None)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--controllers", default="mpc,acc,cacc")
    ap.add_argument("--max-gap", type=float, default=150.0)
    a = ap.parse_args()
    road_m, boundary_m = 3650.0, 500.0  # workflows/paper.toml: road.length_m, road.boundary_m
    if a.runs:
        runs(a.runs, road_m, boundary_m, a.max_gap)
        return
    seeds = [int(s) for s in a.seeds.split(",")]
    rows = pd.read_parquet(f"{a.out}/scenarios.parquet")
    rows = rows[rows.seed.isin(seeds)]
    rec = []
    for r in rows.itertuples():
        if r.penetration > 0 and r.cav_controller not in a.controllers.split(","):
            continue
        t0 = r.warmup_end_s
        per = classes_of(a.out, r.scenario_id, road_m, boundary_m, t0, t0 + r.duration_s,
                         a.max_gap)
        for region, res in per.items():
            for k, (u, h, n) in res.items():
                rec.append(dict(controller=r.cav_controller, penetration=r.penetration,
                                seed=r.seed, region=region, cls=k, u=u, h=h, n=n,
                                supported=r.supported_flow_vph))
    df = pd.DataFrame(rec)
    ref = df[df.penetration == 0]
    for region in ("entry", "control volume"):
        print(f"\n## {region}: time headway h by class (s) and its term in the predicted flow "
              f"change (veh/h at the reference flow), mean over seeds {seeds}")
        href = {s: float(g.h.iloc[0]) for s, g in ref[ref.region == region].groupby("seed")}
        print("| controller | CAVs | supported flow (veh/h) | predicted 3600/(sum u h) | "
              + " | ".join(f"{k}: u / h / term" for k in CLASSES) + " |")
        print("|---" * (4 + len(CLASSES)) + "|")
        sub = df[df.region == region]
        for (ctrl, p), g in sub.groupby(["controller", "penetration"], sort=True):
            terms, pred, cells = {k: [] for k in CLASSES}, [], {k: [] for k in CLASSES}
            for s, gs in g.groupby("seed"):
                h_ref = href[s]
                q_ref = 3600.0 / h_ref
                inv_q = float((gs.u * gs.h).sum())
                pred.append(3600.0 / inv_q)
                for k in CLASSES:
                    row = gs[gs.cls == k]
                    if len(row):
                        u, h = float(row.u.iloc[0]), float(row.h.iloc[0])
                        # a term of 1/q -> veh/h at the reference flow (first order)
                        terms[k].append(-q_ref * q_ref / 3600.0 * u * (h - h_ref))
                        cells[k].append((u, h))
            sup = g.groupby("seed").supported.first().mean()
            parts = []
            for k in CLASSES:
                if cells[k]:
                    u = np.mean([c[0] for c in cells[k]])
                    h = np.mean([c[1] for c in cells[k]])
                    parts.append(f"{u:.2f} / {h:.2f} / {np.mean(terms[k]):+.0f}")
                else:
                    parts.append("-")
            print(f"| {ctrl} | {100 * p:.0f} % | {sup:.0f} | {np.mean(pred):.0f} | "
                  + " | ".join(parts) + " |")


if __name__ == "__main__":
    main()
