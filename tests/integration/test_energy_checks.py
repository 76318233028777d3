"""Input checks and honest statuses on real SUMO trajectories and the real FMUs (issue 9).

One short real traffic run (libsumo, 1800 veh/h, half the vehicles SUMO-ACC CAVs, 200 s) is
made for the module. Defects are injected into copies of one of its vehicles; each must fail
with its own reason while the untouched vehicles pass every check. Expected statuses are
written out by hand from the injected numbers, not produced by the code under test.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from pipeline import store
from pipeline.workflow import load_workflow
from pipeline.energy.aggregate import fleet_table, read_scenarios
from pipeline.energy.cycle import CycleRules, build_cycle
from pipeline.energy.stage import ChunkTask, evaluate_chunk
from pipeline.energy.status import Kind, Reason, parse_status, row_texts
from pipeline.errors import ExitCode
from pipeline.traffic.stage import run_traffic

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
SETTINGS = ["study.flows_vph=[1800]", "study.penetrations=[0.5]", "study.duration_s=200",
            "study.seeds=[1]", 'study.cav_controllers=["acc"]']
POWERTRAINS = ("cv", "ev", "hev")
INPUT_REASONS = {Reason.NOT_FINITE, Reason.TIME_NOT_INCREASING, Reason.TIME_GAP,
                 Reason.TIME_STEP, Reason.NEGATIVE_SPEED, Reason.SPEED_HIGH,
                 Reason.POSITION_DECREASING, Reason.POSITION_JUMP, Reason.ACCEL_MISMATCH,
                 Reason.ACCEL_BOUND, Reason.EMPTY, Reason.RAGGED}


@pytest.fixture(scope="module")
def sumo(tmp_path_factory):
    out = tmp_path_factory.mktemp("sumo")
    wf = load_workflow(ROOT / "workflows" / "smoke.toml", SETTINGS)
    run_traffic(wf, out, progress=False)
    (sid,) = store.list_partitions(out, "trajectories")
    traj = store.read_partition(out, "trajectories", sid).drop(columns="scenario_id")
    row = read_scenarios(out)[sid]
    rules = CycleRules.from_workflow(wf, row["warmup_end_s"], row["duration_s"])
    return wf, out, sid, traj, rules


@pytest.fixture(scope="module")
def fmu_pairs():
    from pipeline.fmus.build import ensure_built

    built = ensure_built(ROOT / "fmus")
    return tuple((p, str(built[p])) for p in POWERTRAINS)


def _full_traverse_cav(traj: pd.DataFrame, rules: CycleRules) -> pd.DataFrame:
    """A CAV observed from the road entry to the exit that entered after warm-up (chosen from
    the raw positions, not by the code under test)."""
    g = traj[traj.driver == "cav"].groupby("vehicle_id")
    span = g.agg(x0=("position_m", "min"), x1=("position_m", "max"), t0=("time_s", "min"))
    fit = span[(span.x0 < 10) & (span.x1 > rules.road_length_m - 10)
               & (span.t0 > rules.warmup_end_s)]
    assert len(fit) >= 3
    vid = fit.index[len(fit) // 2]
    return traj[traj.vehicle_id == vid].sort_values("time_s").reset_index(drop=True)


def test_real_sumo_traces_pass_every_input_check(sumo):
    _, _, _, traj, rules = sumo
    reasons = {}
    for vid, g in traj.groupby("vehicle_id"):
        g = g.sort_values("time_s")
        out = build_cycle(g.time_s.to_numpy(), g.position_m.to_numpy(), g.speed_mps.to_numpy(),
                          rules, g.accel_mps2.to_numpy())
        reasons[vid] = out.status.reason
    assert len(reasons) > 50
    assert not INPUT_REASONS & set(reasons.values()), {
        v: r for v, r in reasons.items() if r in INPUT_REASONS}
    assert list(reasons.values()).count(Reason.OK) > 20


def _defects(car: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, str]]:
    """Copies of ``car`` with one defect each, and the status each must get (by hand)."""
    k = len(car) // 2
    t_k = car.time_s[k]
    out, expected = [], {}

    def add(name, df, status):
        out.append(df.assign(vehicle_id=name))
        expected[name] = status

    spike = car.copy()
    spike.loc[k, "speed_mps"] = 1000.0
    # 55 mph + 5 mph (humans' fastest desired speed) + 5 m/s margin = 31.8224 m/s
    add("spike", spike, f"failed: speed 1000 m/s above 31.82 m/s at t={t_k:.1f} s")
    jump = car.copy()
    jump.loc[k:, "position_m"] += 500.0
    step = 0.1 * (car.speed_mps[k - 1] + car.speed_mps[k]) / 2
    moved = car.position_m[k] - car.position_m[k - 1] + 500.0
    add("jump", jump, f"failed: position moved {moved:.4g} m in one step where the speeds "
                      f"give {step:.4g} m at t={t_k:.1f} s")
    nan = car.copy()
    nan.loc[k, "speed_mps"] = np.nan
    add("nan", nan, f"failed: NaN in speed_mps (1 of {len(car)} samples)")
    gap = car.drop(index=range(k, k + 10))  # 1 s of samples missing
    add("gap", gap, f"failed: time gap of 1.1 s at t={car.time_s[k - 1]:.1f} s")
    back = car.copy()
    back.loc[k, "position_m"] = car.position_m[k - 1] - 1.0
    add("back", back, f"failed: position decreasing by 1 m at t={t_k:.1f} s")
    acc = car.copy()
    acc.loc[k, "accel_mps2"] += 1.0
    dvdt = (np.float64(car.speed_mps[k]) - np.float64(car.speed_mps[k - 1])) / 0.1
    add("accel", acc, f"failed: acceleration {acc.accel_mps2[k]:.4g} m/s^2 where the speed "
                      f"change gives {dvdt:.4g} m/s^2 at t={t_k:.1f} s")
    return pd.concat(out, ignore_index=True), expected


def _evaluate(tmp: Path, sid: str, traj: pd.DataFrame, rules: CycleRules, fmu_pairs,
              ids=None) -> pd.DataFrame:
    store.write_partition(tmp, "trajectories", sid, pa.Table.from_pandas(traj, preserve_index=False))
    ids = tuple(sorted(traj.vehicle_id.unique())) if ids is None else ids
    return evaluate_chunk(ChunkTask(str(tmp), sid, ids, rules, fmu_pairs)).to_pandas()


def test_injected_defects_fail_with_their_reason(sumo, fmu_pairs, tmp_path):
    _, _, sid, traj, rules = sumo
    car = _full_traverse_cav(traj, rules)
    bad, expected = _defects(car)
    out = _evaluate(tmp_path, sid, pd.concat([car, bad], ignore_index=True), rules, fmu_pairs)
    out["status"] = row_texts(out)  # compare the one-line forms
    by = out.set_index(["vehicle_id", "powertrain"])
    for name, status in expected.items():
        rows = by.loc[name]
        assert list(rows.index) == list(POWERTRAINS)
        assert (rows.status == status).all(), (name, rows.status.iloc[0], status)
        assert rows[["distance_m", "energy_mj", "fuel_l"]].isna().all().all()
    # the untouched original is evaluated: ok where the model followed it
    orig = by.loc[car.vehicle_id[0]]
    for pt in ("cv", "ev"):
        assert orig.status[pt] == "ok" and orig.distance_m[pt] > 2600
    err = orig.max_trace_error_mps["hev"]  # kept on a trace-not-followed row
    assert orig.status["hev"] == ("ok" if err <= 0.25 else
                                  f"failed: trace not followed ({err:.4g} m/s, limit 0.25 m/s)")


def _surge(car: pd.DataFrame, at_m: float, accel_mps2: float = 3.5, half_s: float = 1.5
           ) -> pd.DataFrame:
    """``car`` with a surge where it passes ``at_m`` (inside the control volume, where the
    trace error counts): +accel for half_s, then -accel back to the recorded speed, positions
    and accelerations kept consistent (the input checks pass). At 20-25 m/s it asks 1868 kg x
    3.5 m/s^2 x 22 m/s = 144 kW at the wheels on top of the road load, more than the three
    powertrains deliver there: none follows it exactly."""
    dt = 0.1
    n = int(round(half_s / dt))
    k = int(np.searchsorted(car.position_m.to_numpy(), at_m))
    out = car.copy()
    dv = np.r_[np.arange(1, n + 1), np.arange(n - 1, -1, -1)] * accel_mps2 * dt
    v = out.speed_mps.to_numpy(dtype=float).copy()
    v[k + 1: k + 1 + 2 * n] += dv
    x = out.position_m.to_numpy(dtype=float).copy()
    extra = np.cumsum(0.5 * (np.r_[0.0, dv[:-1]] + dv) * dt)  # ballistic, as SUMO integrates
    x[k + 1: k + 1 + 2 * n] += extra
    x[k + 1 + 2 * n:] += extra[-1]
    out["speed_mps"], out["position_m"] = v.astype(car.speed_mps.dtype), x.astype(car.position_m.dtype)
    a = np.r_[out.accel_mps2.iloc[0], np.diff(out.speed_mps.to_numpy(dtype=float)) / dt]
    out["accel_mps2"] = a.astype(car.accel_mps2.dtype)
    return out


def test_trace_error_above_the_threshold_fails_the_row(sumo, fmu_pairs, tmp_path):
    wf, _, sid, traj, rules = sumo
    # Humans drive calmly since issue 18: every SUMO trace here is followed exactly (trace
    # error 0). So five human traces as recorded and the same five with a surge that no
    # powertrain can follow; the first run's limit (5 m/s, the largest allowed) lets every
    # surge row be evaluated and carry its error.
    g = traj[traj.driver == "human"].groupby("vehicle_id")
    span = g.agg(x0=("position_m", "min"), x1=("position_m", "max"), t0=("time_s", "min"))
    full = sorted(span[(span.x0 < 10) & (span.x1 > rules.road_length_m - 10)
                       & (span.t0 > rules.warmup_end_s)].index)[:5]
    assert len(full) == 5
    surged = [_surge(traj[traj.vehicle_id == v].sort_values("time_s").reset_index(drop=True),
                     rules.road_length_m / 2).assign(vehicle_id=f"{v}_surge") for v in full]
    traj = pd.concat([traj, *surged], ignore_index=True)
    ids = tuple(sorted([*full, *(f"{v}_surge" for v in full)]))
    limit = 0.02

    def rules_at(limit_mps: float) -> CycleRules:
        r = CycleRules.from_workflow(
            load_workflow(ROOT / "workflows" / "smoke.toml",
                          SETTINGS + [f"energy.max_trace_error_mps={limit_mps}"]),
            rules.warmup_end_s, rules.window_end_s - rules.warmup_end_s)
        assert r.max_trace_error_mps == limit_mps
        return r

    base = _evaluate(tmp_path / "a", sid, traj, rules_at(5.0), fmu_pairs, ids)
    strict = _evaluate(tmp_path / "b", sid, traj, rules_at(limit), fmu_pairs, ids)
    strict_text = row_texts(strict)
    key = ["vehicle_id", "powertrain"]
    both = base.merge(strict.assign(text=strict_text), on=key, suffixes=("", "_strict"))
    evaluated = both[both.status == "ok"]  # (the first run's ok rows carry their error)
    above = evaluated.max_trace_error_mps > limit
    assert above.any() and (~above).any(), both[["vehicle_id", "powertrain", "status",
                                                 "max_trace_error_mps"]].to_string()
    assert set(evaluated[above].vehicle_id) == {f"{v}_surge" for v in full}, evaluated
    # above the limit: failed, with the error (from the other run) in the status; else ok
    for r in evaluated[above].itertuples():
        assert r.text == (f"failed: trace not followed ({r.max_trace_error_mps:.4g} "
                                   f"m/s, limit 0.02 m/s)")
        assert np.isnan(r.energy_mj_strict) and r.max_trace_error_mps_strict == r.max_trace_error_mps
    assert (evaluated[~above].status_strict == "ok").all()
    # the fleet figures leave them out and count them per powertrain
    fleet = fleet_table(strict.assign(scenario_id=sid), None).set_index("powertrain")
    for pt, grp in evaluated.groupby("powertrain"):
        ok = grp[grp.max_trace_error_mps <= limit]
        assert fleet.loc[pt, "n_trace_not_followed"] == (grp.max_trace_error_mps > limit).sum()
        assert fleet.loc[pt, "n_ok"] == len(ok)
        assert fleet.loc[pt, "n_all"] == len(ok)  # the rows summed into the fleet figures
        if len(ok):
            assert fleet.loc[pt, "energy_mj_per_km_all"] == pytest.approx(
                ok.energy_mj.sum() / ok.distance_m.sum() * 1000)


def test_cli_exit_code_and_summary_count_the_failed_rows(sumo, tmp_path):
    wf, out0, sid, traj, rules = sumo
    out = tmp_path / "run"
    shutil.copytree(out0, out)
    # Only CV and EV, with a trace rule no model misses, so that only the injected defect fails.
    cmd = [sys.executable, "-m", "pipeline.cli", "run", "energy", "-w",
           str(ROOT / "workflows" / "smoke.toml"), "--out", str(out), "--workers", "1",
           *[a for s in SETTINGS + ['energy.powertrains=["cv","ev"]',
                                    "energy.max_trace_error_mps=5.0"] for a in ("--set", s)]]
    clean = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert clean.returncode == ExitCode.OK, clean.stderr
    assert " 0 failed" in clean.stderr
    car = _full_traverse_cav(traj, rules)
    bad, _ = _defects(car)
    spiked = pd.concat([traj, bad[bad.vehicle_id == "spike"]], ignore_index=True)
    store.write_partition(out, "trajectories", sid,
                          pa.Table.from_pandas(spiked, preserve_index=False))
    again = subprocess.run(cmd + ["--rerun-stale"], cwd=ROOT, capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == ExitCode.ROWS_FAILED, again.stderr
    summary = next(line for line in again.stderr.splitlines()
                   if "vehicle-powertrain rows:" in line)
    assert " 2 failed (cv: 1 speed above bound; ev: 1 speed above bound;" in summary
    energy = store.read_dataset(out, "energy")
    kinds = energy.status.map(Kind)
    assert (kinds == Kind.FAILED).sum() == 2
    assert set(energy[kinds == Kind.FAILED].vehicle_id) == {"spike"}
