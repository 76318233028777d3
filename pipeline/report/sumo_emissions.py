"""SUMO's own emission models on the study's trajectories: a reference beside our FMUs.

Every vehicle whose energy rows are ``ok`` is replayed in SUMO (libsumo) on a straight, flat
lane: it departs at its measured part's first speed, and at every step its speed is set to the
stored speed with speed mode 0, so SUMO's speed and acceleration are exactly the trace's
(``a_k = (v_k - v_{k-1}) / dt``; probed: speed equal to the trace at every step, distance within
one step's travel). SUMO then evaluates its emission model for the vehicle's emission class at
each step; we sum ``getFuelConsumption`` (mg/s, SUMO >= 1.14) and
``getElectricityConsumption`` (Wh/s) times the step. The warm-up ramp of our cycles is not
replayed: the measured part is all that is compared.

Classes (``CLASSES``): ``HBEFA4/PC_petrol_Euro-6ab`` for the CV (HBEFA 4.2's Euro 6ab petrol
passenger car in SUMO's continuous reformulation: a fit over speed and acceleration for an
average car of that class, with no vehicle parameters) and ``MMPEVEM`` for the EV (the MMP
electric-vehicle model of RWTH Aachen, Badalian et al., ITSC 2021, DOI
10.1109/ITSC48978.2021.9564463). MMPEVEM is a physical model; with SUMO's default parameters
(a 1794 kg car) it declares many of the study's human traces infeasible, so it gets the
study EV's vehicle-level figures from ``vehicle_models/ev/parameters.toml`` (``ev_params``:
mass, CdA, Crr, wheel radius and inertia, reduction, machine torque and power, battery
resistance, voltage and charge-power limit, auxiliary load) and keeps SUMO's default machine
loss map and its "recuperate all the machine can" braking. Both remain generic models, not the
study's vehicles: the reference shows whether SUMO's models agree on the *relative* effects
(savings, CAV over human), not on absolute figures. Fuel mass becomes litres with our CV's
fuel density (``vehicle_models/cv/parameters.toml``).

MMPEVEM returns NaN for a step whose demand exceeds its machine limits (``compute`` in SUMO's
``HelpersMMPEVEM.cpp``); such a vehicle's EV figure is left out (``ev_invalid_steps`` > 0) and
the report counts them.

Vehicles are replayed in batches of ``BATCH`` on one lane at once: with speed mode 0 and
collisions ignored, they do not interact (each one's speed is imposed). The result is stored as the
catalog's ``sumo_emissions`` dataset with a fingerprint of its inputs (the trajectory partitions'
fingerprints, the classes, this code); a rerun with the same fingerprint reuses it.
"""

from __future__ import annotations

import tempfile
import uuid
from pathlib import Path

import libsumo
import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline import catalog, cluster, store
from pipeline.fmus.sources import load_parameters
from pipeline.provenance import Fingerprint, code_version
from pipeline.report.cycles import rules_from_config, vehicle_cycles
from pipeline.traffic.scenario import network_xml

CLASSES = {"cv": "HBEFA4/PC_petrol_Euro-6ab", "ev": "MMPEVEM"}
DATASET = catalog.sumo_emissions
SCHEMA = DATASET.schema
BATCH = 250


def ev_params() -> dict[str, float]:
    """MMPEVEM's vehicle parameters from the study EV (see the module docstring). The model
    uses only the product of frontal area and drag coefficient: the split (2.7 m² x Cd) is
    arbitrary. Inertia: wheels plus the machine rotor reflected through the reduction
    (``motor_inertia_kgm2 x reduction_ratio²``). Voltage: open-circuit at the initial SOC."""
    p = {k: float(v["value"]) for k, v in load_parameters("ev")["parameters"].items()
         if isinstance(v, dict) and isinstance(v.get("value"), (int, float))}
    area_m2 = 2.7
    soc = p["soc_initial"]
    return {
        "vehicleMass": p["mass_kg"], "frontSurfaceArea": area_m2,
        "airDragCoefficient": p["cda_m2"] / area_m2, "rollDragCoefficient": p["crr"],
        "wheelRadius": p["wheel_radius_m"],
        "internalMomentOfInertia": p["wheel_inertia_kgm2"]
        + p["motor_inertia_kgm2"] * p["reduction_ratio"] ** 2,
        "gearRatio": p["reduction_ratio"], "gearEfficiency": p["reduction_efficiency"],
        "maximumTorque": p["motor_torque_max_nm"], "maximumPower": p["motor_power_max_w"],
        "maximumRecuperationTorque": p["motor_torque_max_nm"],
        "maximumRecuperationPower": p["battery_power_charge_max_w"],
        "internalBatteryResistance": p["battery_resistance_ohm"],
        "nominalBatteryVoltage": p["battery_voc_soc0_v"]
        + soc * (p["battery_voc_soc1_v"] - p["battery_voc_soc0_v"]),
        "constantPowerIntake": p["aux_power_w"],
    }


def _routes_xml(batches: list[list[tuple[int, float]]], starts_s: list[float]) -> str:
    lines = ["<routes>",
             f'  <vType id="cv" emissionClass="{CLASSES["cv"]}" maxSpeed="60" speedFactor="1" '
             'minGap="0"/>',
             f'  <vType id="ev" emissionClass="{CLASSES["ev"]}" vClass="evehicle" maxSpeed="60" '
             'speedFactor="1" minGap="0">',
             # MMPEVEM reads its energy parameters only for a type with a battery device (SUMO
             # docs, Models/MMPEVEM); the device's state does not feed back into the model.
             '    <param key="has.battery.device" value="true"/>',
             *(f'    <param key="{k}" value="{v:.6g}"/>' for k, v in ev_params().items()),
             '  </vType>',
             '  <route id="r" edges="road"/>']
    for batch, t0 in zip(batches, starts_s):
        for key, v0 in batch:
            for typ in ("cv", "ev"):
                lines.append(f'  <vehicle id="{typ}{key}" type="{typ}" route="r" '
                             f'depart="{t0:.3f}" departPos="0" departSpeed="{v0:.6f}" '
                             'insertionChecks="none"/>')
    lines.append("</routes>")
    return "\n".join(lines)


def replay(traces: dict[str, np.ndarray], dt_s: float, length_m: float) -> pd.DataFrame:
    """Fuel (g) of the CV class and electricity (Wh) of the EV class for every speed trace
    (key -> speeds at ``dt_s``, first sample = departure); one libsumo run. Call in a process of
    its own (libsumo holds one simulation per process)."""
    names = list(traces)
    traces = [traces[k] for k in names]  # SUMO ids are "cv<i>" / "ev<i>" (any key is allowed here)
    keys = list(range(len(traces)))
    batches = [keys[i:i + BATCH] for i in range(0, len(keys), BATCH)]
    starts, t = [], dt_s
    for b in batches:
        starts.append(t)
        t += (max(len(traces[k]) for k in b) + 2) * dt_s
    tmp = Path(tempfile.mkdtemp(prefix="sumo_emissions_"))
    (tmp / "road.net.xml").write_text(network_xml(length_m + 100.0, 45.0))
    (tmp / "r.rou.xml").write_text(_routes_xml(
        [[(k, float(traces[k][0])) for k in b] for b in batches], starts))
    libsumo.start(["sumo", "-n", str(tmp / "road.net.xml"), "-r", str(tmp / "r.rou.xml"),
                   "--step-length", f"{dt_s}", "--collision.action", "none", "--no-step-log",
                   "--no-warnings", "--begin", "0"])
    veh = libsumo.vehicle
    # The loop below makes four libsumo calls per trace and step: ids, bound methods and the
    # speeds as Python floats are made once (measured on a paper scenario: see the commit).
    cv = [f"cv{k}" for k in keys]
    ev = [f"ev{k}" for k in keys]
    speeds = [traces[k].tolist() for k in keys]
    lengths = [len(x) for x in speeds]
    set_speed, fuel, elec = veh.setSpeed, veh.getFuelConsumption, veh.getElectricityConsumption
    out = {k: [0.0, 0.0, 0.0, 0] for k in keys}  # fuel g, electricity Wh, distance m, NaN steps
    try:
        for b, t0 in zip(batches, starts):
            while libsumo.simulation.getTime() < t0 - 1e-9:
                libsumo.simulationStep()
            libsumo.simulationStep()  # the batch departs at its first sample's speed
            for k in b:
                veh.setSpeedMode(cv[k], 0)
                veh.setSpeedMode(ev[k], 0)
            n = max(lengths[k] for k in b)
            active = list(b)
            for i in range(1, n + 1):
                for k in [k for k in active if i >= lengths[k]]:
                    # Trace over: stop it (speed mode 0 stops at once) so it stays on the lane.
                    out[k][2] = veh.getDistance(cv[k])
                    set_speed(cv[k], 0.0)
                    set_speed(ev[k], 0.0)
                active = [k for k in active if i < lengths[k]]
                if not active:
                    break
                for k in active:
                    v = speeds[k][i]
                    set_speed(cv[k], v)
                    set_speed(ev[k], v)
                libsumo.simulationStep()
                for k in active:
                    acc = out[k]
                    acc[0] += fuel(cv[k]) * dt_s / 1000.0  # mg -> g
                    wh_per_s = elec(ev[k])
                    if wh_per_s == wh_per_s:
                        acc[1] += wh_per_s * dt_s  # Wh/s -> Wh
                    else:  # beyond the model's machine limits (module docstring)
                        acc[3] += 1
            for k in b:
                veh.remove(cv[k])
                veh.remove(ev[k])
    finally:
        libsumo.close()
    return pd.DataFrame({"key": names, "cv_fuel_g": [out[k][0] for k in keys],
                         "ev_electricity_wh": [out[k][1] if not out[k][3] else np.nan
                                               for k in keys],
                         "ev_invalid_steps": [out[k][3] for k in keys],
                         "sumo_distance_m": [out[k][2] for k in keys]})


def _traces(out_dir: Path, sid: str, rules, vids: list[str]) -> tuple[dict, dict]:
    """The measured part of every replayed vehicle's cycle (vehicle -> speeds) and its driver."""
    cycles = vehicle_cycles(Path(out_dir), sid, rules, vids)
    return ({vid: c.speed_mps[c.n_warmup:] for vid, (_, c) in cycles.items()},
            {vid: drv for vid, (drv, _) in cycles.items()})


def _scenario(out_dir: str, sid: str, cfg: dict, warm: float, dur: float, vids: list[str],
              shipped: tuple[dict, dict] | None = None) -> pd.DataFrame:
    """One scenario's reference rows; runs in a fresh process (libsumo). ``shipped``: the
    traces and drivers, built by the driver for workers that cannot see ``out_dir``."""
    rules = rules_from_config(cfg, warm, dur)
    traces, drivers = shipped if shipped is not None else _traces(out_dir, sid, rules, vids)
    if not traces:
        return pd.DataFrame(columns=SCHEMA.names)
    res = replay(traces, rules.dt_s, rules.road_length_m)
    res["scenario_id"] = sid
    res["vehicle_id"] = res["key"]
    res["driver"] = [drivers[k] for k in res["key"]]
    # Distance and duration of the measured part as the energy stage counts them.
    res["distance_m"] = [float(traces[k][1:].sum() * rules.dt_s) for k in res["key"]]
    res["duration_s"] = [(len(traces[k]) - 1) * rules.dt_s for k in res["key"]]
    return res[SCHEMA.names]


def _scenario_task(*args) -> pd.DataFrame:
    """The dask task of one scenario: :func:`_scenario` in a fresh process (libsumo)."""
    return cluster.in_fresh_process(f"report: SUMO emissions of {args[1]}", _scenario, args)


def fingerprint(out_dir: Path, scenario_ids: list[str]) -> Fingerprint:
    inputs = {}
    for sid in scenario_ids:
        fp = store.read_fingerprint(catalog.trajectories.partition_path(out_dir, sid))
        inputs[sid] = fp.digest if fp is not None else "none"
    return Fingerprint(DATASET.name, config={"classes": CLASSES, "ev": ev_params()},
                       code=code_version("report"), inputs=inputs)


def evaluate(out_dir: Path, scen: pd.DataFrame, cfg: dict, ok_vehicles: dict[str, list[str]],
             workers: int = 2) -> tuple[pd.DataFrame, bool]:
    """The per-vehicle reference table (stored, reused when its fingerprint matches) and
    whether it was reused. ``ok_vehicles``: scenario id -> vehicles to replay."""
    path = DATASET.path(out_dir)
    sids = sorted(ok_vehicles)
    fp = fingerprint(out_dir, sids)
    if path.exists() and store.read_fingerprint(path) == fp:
        return store.read_table(path).to_pandas(), True
    rows = scen.set_index("scenario_id")
    tasks = [(str(out_dir), sid, cfg, float(rows.at[sid, "warmup_end_s"]),
              float(rows.at[sid, "duration_s"]), ok_vehicles[sid]) for sid in sids]
    parts = []
    if tasks:
        # The engine of both stages (pipeline/cluster.py): the study's cluster inside a study,
        # else a local one of ``workers``; each scenario replays in a fresh process.
        with cluster.client(None, max(1, min(workers, len(tasks)))) as client:
            by_value = not cluster.is_local(client)  # workers that cannot see out_dir
            token = uuid.uuid4().hex[:8]
            futures = []
            for t in tasks:
                shipped = None
                if by_value:
                    shipped = _traces(out_dir, t[1], rules_from_config(cfg, t[3], t[4]), t[5])
                futures.append(client.submit(_scenario_task, *t, shipped, pure=False,
                                             key=f"sumo-emissions-{token}-{t[1]}"))
            parts = client.gather(futures)
    table = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=SCHEMA.names)
    DATASET.write_table(out_dir, pa.Table.from_pandas(table, schema=SCHEMA, preserve_index=False),
                        fp)
    return table, False


def fuel_density_kg_per_l() -> float:
    return float(load_parameters("cv")["parameters"]["fuel_density_kg_per_l"]["value"])


def fleet(per_vehicle: pd.DataFrame) -> pd.DataFrame:
    """Per scenario and group (all / human / cav): distance-weighted L/100 km (CV class) and
    kWh/100 km (EV class), like ``fleet.parquet``."""
    density = fuel_density_kg_per_l()
    rows = []
    for sid, g in per_vehicle.groupby("scenario_id"):
        r = {"scenario_id": sid}
        for grp, sub in (("all", g), ("human", g[g["driver"] == "human"]),
                         ("cav", g[g["driver"] == "cav"])):
            km = sub["distance_m"].sum() / 1000.0
            r[f"sumo_cv_l_per_100km_{grp}"] = (sub["cv_fuel_g"].sum() / 1000.0 / density
                                               / km * 100.0) if km > 0 else np.nan
            ev = sub[np.isfinite(sub["ev_electricity_wh"])]  # feasible for the EV model only
            km = ev["distance_m"].sum() / 1000.0
            r[f"sumo_ev_kwh_per_100km_{grp}"] = (ev["ev_electricity_wh"].sum() / 1000.0 / km
                                                 * 100.0) if km > 0 else np.nan
        rows.append(r)
    return pd.DataFrame(rows)
