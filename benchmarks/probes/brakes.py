"""All-human and 100 % MPC energy per km and where it goes (braking at the wheels, friction, aero)
from the energy rows with status ok of finished study folders: python benchmarks/probes/brakes.py DIR ..."""
import sys, glob, pandas as pd, pyarrow.parquet as pq
for out in sys.argv[1:]:
    rows = []
    for f in glob.glob(f"{out}/energy/**/*.parquet", recursive=True):
        if "p000" not in f and not ("p100" in f and "mpc" in f):
            continue  # only the two rows printed: all-human and 100 % MPC
        t = pq.read_table(f, columns=["scenario_id", "powertrain", "driver", "status", "distance_m", "energy_mj", "brake_friction_kwh", "braking_kwh", "regen_kwh", "aero_kwh", "kinetic_kwh"]).to_pandas()
        rows.append(t)
    d = pd.concat(rows)
    d = d[d.status.astype(str) == "ok"]
    d["mpc100"] = d.scenario_id.str.contains("p100") & d.scenario_id.str.contains("mpc")
    d["human0"] = d.scenario_id.str.contains("p000")
    for lab, m in (("all-human", d.human0), ("100 % MPC", d.mpc100)):
        g = d[m].groupby("powertrain")[["distance_m", "energy_mj", "brake_friction_kwh", "braking_kwh", "aero_kwh", "regen_kwh"]].sum()
        km = g.distance_m / 1000
        print(out.split("/")[-1], lab, " ; ".join(f"{pt}: {g.energy_mj[pt]/km[pt]:.3f} MJ/km, wheel braking {3.6*g.braking_kwh[pt]/km[pt]:.3f} MJ/km, friction {3.6*g.brake_friction_kwh[pt]/km[pt]:.3f}, aero {3.6*g.aero_kwh[pt]/km[pt]:.3f}" for pt in g.index))
