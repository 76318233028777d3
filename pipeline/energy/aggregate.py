"""Fleet energy figures from the per-vehicle energy table: ``DIR/fleet.parquet``.

One row per scenario and powertrain (docs/method.md section 7, figures 4 and 6).

Averaging
---------
A fleet's energy use is **distance-weighted**: the group's total energy over its total distance,
``sum(fuel) / sum(distance)`` and likewise for electricity and energy, i.e. the fuel economy of
the group as if it were one vehicle. It equals the distance-weighted mean of the per-vehicle
figures and, unlike a plain mean of per-vehicle L/100 km, cannot be swung by a few short traces.
Only evaluated vehicles enter the sums (:data:`pipeline.energy.status.COUNTED`: status ``ok``,
and ``unchecked``, a declared backward model whose trace error cannot be measured): a row that
failed an input check, whose model failed, or whose powertrain did not follow the trace
(``failed``, reason ``trace not followed``, see :mod:`pipeline.energy.status`) is left out, as
is an ``excluded`` one. The counts sit beside the figures (``n_ok``, ``n_unchecked``,
``n_failed``, of which ``n_trace_not_followed``, and ``n_excluded``) so a reader sees what was
counted and what was left out. A fleet row is ``ok`` only when every counted row is ``ok``;
with an ``unchecked`` row among them it is ``unchecked`` (its ``reason`` says how many), and
with no counted row at all ``failed``. The table is stored with :data:`pipeline.schema.FLEET`
(units and descriptions in the field metadata; nulls for missing values).

Groups: ``all`` (every ok vehicle), ``human`` and ``cav`` (by the trajectory's ``driver``).
Columns ``fuel_l_per_100km_<group>`` (SOC-corrected fuel, as in the energy table),
``electricity_kwh_per_100km_<group>``, ``energy_mj_per_km_<group>``, ``distance_km_<group>``
and ``n_<group>``.

Savings and improvement
-----------------------
``savings_pct_<group> = 100 (1 - E_group / E_baseline)`` on ``energy_mj_per_km``, the
powertrain's accounted energy (:data:`ACCOUNTING`, :func:`accounted_energy_mj`: CV fuel, HEV
SOC-corrected fuel, EV energy taken from the battery's cells, a declared FMU's declared fuel and
electricity), where the baseline is the all-vehicle figure of
the 0 % penetration scenario(s) at the same flow, matched on ``scenarios.parquet``: same flow,
seed and CAV controller if such a scenario exists, else same flow and seed (the controller is
irrelevant without CAVs), else same flow, pooling every seed (totals over totals). The ids used
are in ``baseline_scenario_ids``. ``savings_pct_human`` thus measures how much humans gain from
driving among CAVs. ``cav_improvement_pct = 100 (1 - E_cav / E_human)`` compares the two groups
within the same scenario. All are NaN where a group or baseline is missing.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import catalog
from pipeline import schema
from pipeline.energy.status import COUNTED, Kind, Reason, check_columns

GROUPS = ("all", "human", "cav")

#: What ``energy_mj`` (energy table) and so ``energy_mj_per_km``, the savings and the CAV-over-
#: human improvement (fleet table) measure, by accounting basis. Report captions quote these.
ACCOUNTING = {
    "fuel": "fuel energy (LHV), SOC-corrected: fuel + battery chemical energy / chain efficiency "
            "(docs/method.md section 6; equals the fuel for a CV, which has no traction battery)",
    "battery": "energy taken from the battery's cells (open-circuit energy, SOC change x OCV: "
               "terminal energy plus the battery's own losses)",
    "declared": "the declared FMU's fuel (LHV) + electricity outputs, as declared",
}

#: The accounting in one sentence, for the report's captions of savings and improvements.
ACCOUNTING_CAPTION = ("Energy accounted per powertrain as the method asks (docs/method.md section 6): CV fuel, HEV SOC-corrected "
                      "fuel (LHV), EV energy taken from the battery's cells (terminal energy plus "
                      "the battery's losses); a declared FMU on its declared fuel + electricity "
                      "(`pipeline.energy.aggregate.ACCOUNTING`).")


def accounted_energy_mj(basis: str, *, fuel_soc_corrected_mj: float = math.nan,
                        battery_chem_mj: float = math.nan, fuel_mj: float = math.nan,
                        electricity_kwh: float = math.nan) -> float:
    """The one definition of a vehicle's accounted energy use (MJ), docs/method.md sections 6-7.

    * ``"fuel"`` (our CV and HEV: models with a fuel): SOC-corrected fuel energy at the lower
      heating value. the method (docs/method.md section 6) asks for SOC-corrected fuel for the charge-sustaining HEV; for the
      CV the correction is zero. Terminal energy (fuel + battery terminal kWh, the accounting
      before issue 19) subtracted the battery's own losses from the HEV's use.
    * ``"battery"`` (our EV): the energy taken from the battery's cells, ``battery_chem_mj``
      (open-circuit voltage x charge, i.e. the SOC change valued at the OCV), not the energy at
      its terminals. It is what has to be put back, and it includes the battery's resistive
      loss, as the CV's and HEV's figures include their engines' losses: terminal energy leaves
      out exactly the loss that grows with harsh driving (I^2 R), which would flatter humans
      in the CAV-over-human comparison.
    * ``"declared"`` (a ``[powertrains.*]`` FMU run step by step by
      :mod:`pipeline.energy.generic_fmu`): its declared fuel output at the declared LHV plus its
      declared electricity output; we cannot know more about a foreign model. A declared FMU
      that offers our whole-cycle interface (one of our models rebuilt, say) has our outputs and
      is accounted like ours (:class:`pipeline.energy.fmu_runner.PowertrainFMU` picks
      ``"fuel"`` when its model description has a fuel LHV and density, else ``"battery"``).
    """
    if basis == "fuel":
        return float(fuel_soc_corrected_mj)
    if basis == "battery":
        return float(battery_chem_mj)
    if basis == "declared":
        return float(fuel_mj) + float(electricity_kwh) * 3.6
    raise ValueError(f"unknown accounting basis {basis!r}; expected one of {', '.join(ACCOUNTING)}")
SCENARIO_KEYS = ("flow_vph", "penetration", "seed", "cav_controller")

# Per-vehicle quantities summed per group; the fuel is the SOC-corrected one (see stage docs).
_SUMS = {"fuel_l": "fuel_soc_corrected_l", "electricity_kwh": "electricity_kwh",
         "energy_mj": "energy_mj", "distance_m": "distance_m"}


def read_scenarios(out_dir: Path) -> dict[str, dict]:
    """``scenarios.parquet`` (or, while the traffic stage runs, ``scenarios/*.parquet``) as
    scenario id -> row dict; empty when neither exists."""
    df = catalog.read_scenarios(out_dir)
    return {} if df is None else {str(r["scenario_id"]): r for r in df.to_dict("records")}


def _group_sums(energy: pd.DataFrame) -> pd.DataFrame:
    """Totals per (scenario, powertrain, group) over ok rows, as a wide frame."""
    ok = energy[energy["status"].isin([k.value for k in COUNTED])]
    cols = list(_SUMS.values())
    by_driver = ok.groupby(["scenario_id", "powertrain", "driver"])[cols].sum()
    by_driver["n"] = ok.groupby(["scenario_id", "powertrain", "driver"]).size()
    total = by_driver.groupby(level=["scenario_id", "powertrain"]).sum()
    total["driver"] = "all"
    total = total.set_index("driver", append=True)
    sums = pd.concat([total, by_driver]).rename(columns={v: k for k, v in _SUMS.items()})
    wide = sums.unstack("driver")
    wide.columns = [f"{q}_{g}" for q, g in wide.columns]
    for g in GROUPS:  # a scenario may have no CAVs (or no humans): keep the columns anyway
        for q in (*_SUMS, "n"):
            if f"{q}_{g}" not in wide.columns:
                wide[f"{q}_{g}"] = 0.0
    return wide


def _counts(energy: pd.DataFrame) -> pd.DataFrame:
    keys = [energy["scenario_id"], energy["powertrain"]]
    c = pd.crosstab(keys, energy["status"])
    out = pd.DataFrame(index=c.index)
    out["n_vehicles"] = c.sum(axis=1)
    for k in Kind:
        out[f"n_{k.value}"] = c[k.value] if k.value in c.columns else 0
    not_followed = energy["reason"] == Reason.TRACE_NOT_FOLLOWED.label
    out["n_trace_not_followed"] = not_followed.groupby(keys).sum().reindex(out.index).fillna(0)
    return out


def _ratio(num: pd.Series, den: pd.Series, scale: float) -> pd.Series:
    with np.errstate(divide="ignore", invalid="ignore"):
        return (num / den * scale).where(den > 0)


def _baselines(scen: pd.DataFrame) -> dict[str, list[str]]:
    """Scenario id -> ids of its 0 % penetration baseline(s), per the rule in the docstring."""
    if scen.empty or "penetration" not in scen.columns:
        return {}
    s = scen.copy()
    s["flow_key"] = s["flow_vph"].round(6)
    zero = s[s["penetration"].abs() < 1e-9]
    out = {}
    for sid, row in s.iterrows():
        same_flow = zero[zero["flow_key"] == row["flow_key"]]
        same_seed = same_flow[same_flow["seed"] == row["seed"]]
        same_ctrl = same_seed[same_seed["cav_controller"] == row["cav_controller"]]
        for cand in (same_ctrl, same_seed, same_flow):
            if len(cand):
                out[sid] = sorted(cand.index)
                break
    return out


def fleet_table(energy: pd.DataFrame, scenarios: pd.DataFrame | None = None) -> pd.DataFrame:
    """The fleet table from an energy table (``schema.ENERGY`` rows) and the scenario table.

    Pure: no I/O. ``scenarios`` may be ``None`` (then no savings can be matched).
    """
    if energy.empty:
        return pd.DataFrame()
    check_columns(energy)
    wide = _group_sums(energy).join(_counts(energy), how="right").fillna(
        {f"{q}_{g}": 0.0 for g in GROUPS for q in (*_SUMS, "n")})
    fleet = pd.DataFrame(index=wide.index)
    for c in ("n_vehicles", "n_ok", "n_unchecked", "n_failed", "n_trace_not_followed",
              "n_excluded"):
        fleet[c] = wide[c].astype("int64")
    for g in GROUPS:
        dist = wide[f"distance_m_{g}"]
        fleet[f"n_{g}"] = wide[f"n_{g}"].astype("int64")
        fleet[f"distance_km_{g}"] = dist / 1000.0
        fleet[f"fuel_l_per_100km_{g}"] = _ratio(wide[f"fuel_l_{g}"], dist, 1e5)
        fleet[f"electricity_kwh_per_100km_{g}"] = _ratio(wide[f"electricity_kwh_{g}"], dist, 1e5)
        fleet[f"energy_mj_per_km_{g}"] = _ratio(wide[f"energy_mj_{g}"], dist, 1e3)
    fleet = fleet.reset_index()

    scen = pd.DataFrame(columns=["scenario_id", *SCENARIO_KEYS]) if scenarios is None \
        else scenarios
    scen = scen.drop_duplicates("scenario_id").set_index("scenario_id")
    for k in SCENARIO_KEYS:
        fleet[k] = fleet["scenario_id"].map(scen[k]) if k in scen.columns else None
    fleet["seed"] = fleet["seed"].astype("Int64")  # a missing scenario row: null, not NaN

    # Baseline energy per powertrain: pooled totals over the matched 0 % scenarios.
    base_ids = _baselines(scen) if len(scen) else {}
    totals = wide[["energy_mj_all", "distance_m_all"]]
    base_e, base_str = [], []
    for sid, pt in zip(fleet["scenario_id"], fleet["powertrain"]):
        ids = [i for i in base_ids.get(sid, []) if (i, pt) in totals.index]
        base_str.append(",".join(ids) or None)
        if ids:
            t = totals.loc[[(i, pt) for i in ids]].sum()
            base_e.append(t["energy_mj_all"] / t["distance_m_all"] * 1e3
                          if t["distance_m_all"] > 0 else math.nan)
        else:
            base_e.append(math.nan)
    base = pd.Series(base_e, index=fleet.index, dtype="float64")
    fleet["baseline_scenario_ids"] = base_str
    fleet["baseline_energy_mj_per_km"] = base
    for g in GROUPS:
        fleet[f"savings_pct_{g}"] = 100.0 * (1.0 - fleet[f"energy_mj_per_km_{g}"] / base)
    fleet["cav_improvement_pct"] = 100.0 * (
        1.0 - fleet["energy_mj_per_km_cav"] / fleet["energy_mj_per_km_human"])
    # Nothing evaluated is never success (issue 21.3): a scenario x powertrain without one
    # counted vehicle is a failed row, with why (the CLI exits ROWS_FAILED). Figures that
    # include unchecked rows are never plain ok (issue 21.8).
    status, reason = [], []
    for nv, nu, ne, nf, nc in zip(fleet["n_vehicles"], fleet["n_unchecked"], fleet["n_excluded"],
                                  fleet["n_failed"], fleet["n_ok"] + fleet["n_unchecked"]):
        if nc == 0:
            status.append(Kind.FAILED.value)
            reason.append(f"no vehicle could be evaluated: {ne} of {nv} excluded (partial "
                          f"traverse), {nf} failed; a measured window (study.duration_s) that "
                          f"few vehicles can traverse in leaves none")
        elif nu:
            status.append(Kind.UNCHECKED.value)
            reason.append(f"{nu} of {nc} counted rows unchecked (trace not checked: a "
                          f"backward model without a speed output)")
        else:
            status.append(Kind.OK.value)
            reason.append(None)
    fleet["status"], fleet["reason"] = status, reason
    return fleet[list(schema.FLEET.names)].sort_values(["scenario_id", "powertrain"],
                                                        ignore_index=True)


def write_fleet(out_dir: Path, fingerprint=None) -> pd.DataFrame:
    """Rebuild ``DIR/fleet.parquet`` from ``DIR/energy/`` and ``DIR/scenarios.parquet``
    (``fingerprint``: a ``pipeline.provenance.Fingerprint`` stored in the file's metadata)."""
    out_dir = Path(out_dir)
    try:
        # Every column, not only the nine the fleet table sums: reading a page verifies its
        # checksum, and this is the one read of a partition that an earlier run wrote, so a
        # damaged one is caught here (exit CORRUPT) instead of being counted as fine.
        energy = catalog.energy.read_dataset(out_dir)
    except FileNotFoundError:
        return pd.DataFrame()
    scen = read_scenarios(out_dir)
    scenarios = pd.DataFrame(list(scen.values())) if scen else None
    fleet = fleet_table(energy, scenarios)
    if not fleet.empty:
        table = pa.Table.from_pandas(fleet, schema=schema.FLEET, preserve_index=False)
        catalog.fleet.write_table(out_dir, table, fingerprint)
        fleet = table.to_pandas()  # as stored (the schema's types), so both readings agree
    return fleet
