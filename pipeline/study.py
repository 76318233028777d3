"""The whole study: traffic (with travel-time normalisation), energy, report; resumable.

Travel-time normalisation (docs/method.md section 5): smoother traffic is also faster, which would mix a
kinetic-energy effect into the savings. For every (flow, penetration > 0, seed, controller) the
CAVs' desired (maximum) speed is tuned until the fleet's mean control-volume travel time is
within ``normalisation.tolerance`` of the all-human run at the same flow and seed.

Search. The knee speed ``v_k`` is the all-human reference's space-mean speed in the control
volume (its ``mean_speed_mps``): a fleet that all drove freely at ``v_k`` would take exactly the
reference's mean travel time. On one lane the fleet's travel time hardly responds to a CAV speed
above the platoon speed set by the slower humans, and responds like 1 / speed below it, so:

* the first trial is at the default speed v0 below ``normalisation.knee_first_penetration``
  (default 50 %) CAVs, where the humans set most platoon speeds and v0 mostly meets the
  tolerance at once; from that share on it is at ``v_k``: at 100 % the fleet *is* the
  CAVs and ``v_k`` the predicted answer, and measured on the paper's grid (600 s at 500 / 1250
  / 2000 veh/h, MPC / ACC / CACC, seed 1) ``v_k`` met the +-2 % at 51 of the 54 points with
  >= 50 % CAVs (misses: MPC at 2000 veh/h and 50-70 %, +2.9 to +6.9 %);
* it is at ``v_k`` at every CAV share when the all-human reference has stop-and-go waves
  (its ``waves`` > 0): CAVs at v0 then damp the waves and the fleet is faster than the
  reference, however few they are. Measured on the 2000 veh/h column (1 h, 3 seeds, MPC / ACC
  / CACC, 10-40 % CAVs; docs/calibration.md): v0 met the +-2 % at 5 of 36 points (+1.3 to
  -13.4 %); ``v_k``, where the search tried it (31 points), at 22 (all 9 misses too slow, +2.0
  to +3.6 %: MPC at 10-40 % and one ACC point), and the step after a miss starts from there;
* a fleet too fast above the knee jumps to ``v_k`` next (before: steps of ``v (1 + c)`` chased
  the flat part: 4 trials at 80-90 % CAVs, and at 50-70 % the search stopped unconverged);
* otherwise a step from speed v with relative travel-time change c is ``v (1 + c)``, later
  steps secant steps on (speed, change), limited to twice the current relative change (at most
  15 %) because travel times are noisy, and regula falsi once the root is bracketed, all
  clipped to ``[speed_min_mps, speed_max_mps]``.

The search stops early when two trials on the same side of the knee show that the fleet's
travel time does not respond to the CAV speed (on one lane at mid penetrations the CAVs are held
by slower humans ahead: measured +5.2 % at both 24.6 and 25.9 m/s at 30 % CAVs, 2000 veh/h),
and says so. Each iteration runs every unconverged scenario of the
grid as one parallel batch. Every trial run is kept in ``DIR/normalisation/`` (its own
trajectories and scenario rows), so an interrupted search resumes from the trials already run;
the accepted trial of each grid point is then copied into the main dataset under its grid
scenario id. A grid point whose search does not reach the tolerance keeps its best trial and is
marked ``converged = False`` with the reason, which the report shows.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import catalog, cluster, progress as watch, store
from pipeline.config import Workflow
from pipeline.energy.cycle import CycleRules
from pipeline.energy.stage import fingerprint as energy_fp
from pipeline.energy.stage import run_energy
from pipeline.errors import CorruptPartitionError, StaleError
from pipeline.ledger import ManifestBatch
from pipeline.provenance import Fingerprint, code_version, describe_change
from pipeline.report.report import write_report
from pipeline.traffic import stage as traffic_stage
from pipeline.traffic.stage import Trial
from pipeline.traffic.scenario import Scenario, check_window, scenarios_of



MAX_STEP = 0.15  # largest relative speed change per unbracketed search step
# A trial pair whose travel-time change moved by less than this share of what 1/speed scaling
# predicts means the CAV speed does not govern the fleet's travel time (single lane: CAVs are
# held by slower humans ahead); further trials would only chase noise.
INSENSITIVE_SHARE = 0.2


def _insensitive(history: list[tuple[float, float]], knee_mps: float = 0.0) -> bool:
    """Whether the last two trials show travel time not responding to the CAV speed.

    A pair across the knee says nothing about the response on either side (flat above,
    ~1 / speed below), so only a pair on one side counts."""
    if len(history) < 2:
        return False
    (v0, c0), (v1, c1) = history[-2], history[-1]
    if (v0 > knee_mps) != (v1 > knee_mps) or v0 == v1:
        return False
    # The drop of the travel-time change that T ~ 1 / v predicts for this speed change, and the
    # drop measured, both signed: a change the wrong way (faster CAVs, slower fleet) is noise,
    # not a response (measured, 1 h at 2000 veh/h, 40 % MPC: +2.3 % at 26.2 m/s, +4.6 % at
    # 27.1 m/s; the fleet's flow is set by the CAVs' gaps there, not their speed).
    predicted = (1.0 + c0) * (1.0 - v0 / v1)
    return (c0 - c1) / predicted < INSENSITIVE_SHARE


def _bracketed(history: list[tuple[float, float]]) -> bool:
    """Whether trials lie on both sides: one too fast (change < 0), one too slow (> 0)."""
    return any(c < 0 for _, c in history) and any(c > 0 for _, c in history)


def _search_done(history: list[tuple[float, float]], tolerance: float, knee_mps: float) -> bool:
    """Whether the last trial ends a search: within tolerance, or a travel time that does not
    respond to the CAV speed. Bracketed (a trial on each side), a flat last pair is not the
    end: the response can be a step between them (measured, 10 % MPC at 2000 veh/h: -3.4 % at
    21.83 m/s, -3.8 % at 20.41, +3.6 % at 18.93), and the bracket is still to search."""
    return abs(history[-1][1]) <= tolerance or (not _bracketed(history)
                                                and _insensitive(history, knee_mps))


def _next_speed(history: list[tuple[float, float]], lo: float, hi: float,
                knee_mps: float | None = None) -> float:
    """Next candidate speed from (speed, travel-time change) pairs; see module docstring."""
    v, c = history[-1]
    below = [(vi, ci) for vi, ci in history if ci < 0]  # too fast
    above = [(vi, ci) for vi, ci in history if ci > 0]  # too slow
    if (knee_mps is not None and math.isfinite(knee_mps) and c < 0 and not above
            and all(vi > knee_mps + 1e-3 for vi, _ in history)):
        # Too fast and the knee not tried yet: go there (a model step, not a noisy secant, so
        # no trust region; it brackets the root unless the fleet is too fast even there).
        return float(min(max(knee_mps, lo), hi))
    if below and above:
        # Bracketed: interpolate within the tightest bracket, the pair of speeds one on each
        # side that are nearest each other (regula falsi), guarded to stay strictly inside it.
        # Not the pair of changes nearest zero: near capacity the response is not monotone
        # (faster CAVs can set off a wave and make the fleet slower, issue 18), and a bracket
        # chosen by the changes can enclose a speed already tried, which ended the search
        # (measured, 1 h at 2000 veh/h, 10 % CAVs: 24.59 / 20.36 / 17.84 m/s gave -5.2 / -11.0
        # / +3.1 %; the changes' pair 17.84-24.59 interpolates to 20.36 again).
        (v_a, c_a), (v_b, c_b) = min(((a, b) for a in above for b in below),
                                     key=lambda ab: abs(ab[0][0] - ab[1][0]))
        nxt = v_a + c_a * (v_b - v_a) / (c_a - c_b)
        lo_b, hi_b = sorted((v_a, v_b))
        span = hi_b - lo_b
        nxt = min(max(nxt, lo_b + 0.1 * span), hi_b - 0.1 * span)
    elif len(history) >= 2 and history[-1][0] != history[-2][0] and history[-1][1] != history[-2][1]:
        (v0, c0), (v1, c1) = history[-2], history[-1]
        nxt = v1 - c1 * (v1 - v0) / (c1 - c0)
    else:
        nxt = v * (1.0 + c)
    if not (below and above):
        # Trust region: a secant through two noisy travel times (stochastic traffic) can jump
        # far (seen: 23.7 -> 17.3 m/s for a 1 % change); no step moves more than the
        # travel-time error that motivates it, and never more than MAX_STEP.
        limit = v * min(MAX_STEP, max(2.0 * abs(c), 0.01))
        nxt = min(max(nxt, v - limit), v + limit)
    return float(min(max(nxt, lo), hi))


def _first_speed(sc: Scenario, knee_mps: float, n, reference_waves: float = 0.0) -> float:
    """The first trial's CAV speed: the default, or the knee at high CAV shares or when the
    all-human reference has stop-and-go waves (module docstring)."""
    waves = reference_waves > 0  # (a NaN, which the scenario table never stores, is no wave)
    if (sc.penetration >= n.knee_first_penetration or waves) and math.isfinite(knee_mps):
        return float(min(max(knee_mps, n.speed_min_mps), n.speed_max_mps))
    return sc.cav_max_speed_mps


def _copy_accepted(wf: Workflow, search_dir: Path, out_dir: Path, trial: Trial,
                   grid_id: str, batch: ManifestBatch) -> None:
    """Put an accepted trial into the main dataset under its grid id, storing its trajectories
    once (issue 23.5): the partition file is hard-linked into the main dataset (trajectory
    files carry no scenario id column, and a trial's fingerprint is that of the grid point it
    is accepted as, so the same bytes, footer included, are right for both), copied only where
    the file system has no hard links. The scenario row names the grid id: written anew."""
    fp = traffic_stage.fingerprint(wf, Scenario(**{**dataclasses.asdict(trial)}))
    dst = catalog.trajectories.partition_path(out_dir, grid_id)
    dst_row = catalog.scenario_rows.path(out_dir, grid_id)
    # Every study run replays the search and lands here again: what is already there with
    # this fingerprint (same settings, code and tuned speed; runs are deterministic) is kept.
    sums = {}
    if not _has_fingerprint(dst, fp, out_dir):
        src = catalog.trajectories.partition_path(search_dir, trial.scenario_id)
        if store.read_fingerprint(src) != fp:  # cannot happen unless edited under the run
            raise StaleError(f"{src}: its fingerprint is not that of the accepted trial; rerun "
                             f"the study with --rerun-stale")
        store.link_or_copy(src, dst)
        sums.update(store.partition_checksum(out_dir, catalog.trajectories.relpath, grid_id))
    if not _has_fingerprint(dst_row, fp, out_dir):
        row = store.read_table(catalog.scenario_rows.path(search_dir, trial.scenario_id),
                               search_dir)
        row = row.set_column(0, "scenario_id", pa.array([grid_id]))
        store.write_table_atomic(row, dst_row, fp)
        sums[str(dst_row.relative_to(out_dir))] = store.content_digest(dst_row)
    batch.add(traffic_stage.partition_entries(grid_id, fp), sums)


def _has_fingerprint(path: Path, fp, out_dir: Path) -> bool:
    """Whether ``path`` exists with fingerprint ``fp`` (a damaged footer quarantines it under
    ``out_dir``: False)."""
    if not path.exists():
        return False
    try:
        return store.read_fingerprint(path, out_dir) == fp
    except CorruptPartitionError:
        return False


def normalise_travel_times(wf: Workflow, out_dir: Path, workers: int | None = None,
                           progress: bool = True, scheduler: str | None = None,
                           rerun_stale: bool = False) -> pd.DataFrame:
    """Run the traffic grid with tuned CAV speeds; returns the normalisation table."""
    out_dir = Path(out_dir)
    n = wf.normalisation
    grid = scenarios_of(wf)
    refs = [sc for sc in grid if sc.penetration == 0.0]
    cav = [sc for sc in grid if sc.penetration > 0.0]
    ref_table = traffic_stage.run_traffic(wf, out_dir, workers, scenarios=refs,
                                          progress=progress, scheduler=scheduler,
                                          rerun_stale=rerun_stale)
    t_ref = {(r.flow_vph, r.seed): r.mean_travel_time_s for r in ref_table.itertuples()}
    knee = {(r.flow_vph, r.seed): r.mean_speed_mps for r in ref_table.itertuples()}
    waves = {(r.flow_vph, r.seed): r.waves for r in ref_table.itertuples()}
    search_dir = catalog.normalisation_trials.path(out_dir)
    history: dict[str, list[tuple[float, float]]] = {sc.scenario_id: [] for sc in cav}
    trials: dict[str, list[Trial]] = {sc.scenario_id: [] for sc in cav}
    speed = {sc.scenario_id: _first_speed(sc, knee[(sc.flow_vph, sc.seed)], n,
                                          waves[(sc.flow_vph, sc.seed)]) for sc in cav}
    # Always replay the search: trials already run are read back from search_dir (so a resumed
    # study repeats the same deterministic sequence of speeds without re-simulating).
    active = list(cav)
    stuck: set[str] = set()  # searches that stopped with no new speed to try
    for it in range(n.max_iterations):
        if not active:
            break
        batch = {sc.scenario_id: Trial(**{**dataclasses.asdict(sc),
                                           "cav_max_speed_mps": round(speed[sc.scenario_id], 3)})
                 for sc in active}
        if progress:
            watch.LOG.info(f"normalisation: iteration {it + 1}/{n.max_iterations}, "
                           f"{len(batch)} scenario(s)")
        table = traffic_stage.run_traffic(wf, search_dir, workers, scenarios=list(batch.values()),
                                          progress=progress, scheduler=scheduler,
                                          rerun_stale=rerun_stale).set_index("scenario_id")
        still = []
        for sc in active:
            sid = sc.scenario_id
            tr = batch[sid]
            change = table.loc[tr.scenario_id, "mean_travel_time_s"] / t_ref[(sc.flow_vph, sc.seed)] - 1
            history[sid].append((tr.cav_max_speed_mps, float(change)))
            trials[sid].append(tr)
            if not math.isfinite(change):
                # No vehicle crossed the control volume in the window (or none in the
                # reference): nothing to normalise against; a NaN speed must not be tried.
                continue
            v_k = knee[(sc.flow_vph, sc.seed)]
            if _search_done(history[sid], n.tolerance, v_k):
                continue
            nxt = _next_speed(history[sid], n.speed_min_mps, n.speed_max_mps, v_k)
            if any(abs(nxt - v) < 1e-3 for v, _ in history[sid]):
                stuck.add(sid)  # pinned at a bound or no progress possible: stop searching
                continue
            speed[sid] = nxt
            still.append(sc)
        active = still

    rows = []
    with ManifestBatch(out_dir) as batch:  # one manifest rewrite, not one per scenario
        for sc in cav:
            sid = sc.scenario_id
            k = min(range(len(history[sid])), key=lambda i: abs(history[sid][i][1]))
            best_v, best_c = history[sid][k]
            ok = abs(best_c) <= n.tolerance
            if not math.isfinite(best_c):
                note = ("travel time undefined (no vehicle crossed the control volume in the "
                        "measured window, here or in the all-human reference): not normalised")
            elif ok:
                note = None  # converged: nothing to say (null, schema.NORMALISATION)
            elif _search_done(history[sid], n.tolerance, knee[(sc.flow_vph, sc.seed)]):
                # not within tolerance, so the search ended on an unbracketed flat pair
                why = ("CAVs held by slower vehicles ahead on the single lane" if best_c < 0 else
                       "the fleet is slower than all-human at every CAV speed tried; seen near "
                       "capacity, 2000 veh/h with 10-50 % MPC CAVs")
                note = (f"closest {best_c:+.1%} after {len(history[sid])} trial(s); the fleet's "
                        f"travel time does not respond to the CAV speed ({why})")
            elif any(v in (n.speed_min_mps, n.speed_max_mps) for v, _ in history[sid]):
                note = f"closest {best_c:+.1%} after {len(history[sid])} trial(s); speed bound reached"
            elif sid in stuck:
                note = (f"closest {best_c:+.1%} after {len(history[sid])} trial(s); no untried "
                        f"speed left in the bracket")
            else:
                note = f"closest {best_c:+.1%} after {len(history[sid])} trial(s); iteration limit"
            _copy_accepted(wf, search_dir, out_dir, trials[sid][k], sid, batch)
            t_ref_s = t_ref[(sc.flow_vph, sc.seed)]
            rows.append({"scenario_id": sid, "flow_vph": sc.flow_vph, "penetration": sc.penetration,
                         "seed": sc.seed, "cav_controller": sc.cav_controller,
                         "cav_max_speed_mps": best_v, "reference_travel_time_s": t_ref_s,
                         "mean_travel_time_s": t_ref_s * (1 + best_c), "travel_time_change": best_c,
                         "iterations": len(history[sid]), "converged": ok, "note": note})
    for r in refs:
        t = t_ref[(r.flow_vph, r.seed)]
        rows.append({"scenario_id": r.scenario_id, "flow_vph": r.flow_vph,
                     "penetration": 0.0, "seed": r.seed, "cav_controller": r.cav_controller,
                     "cav_max_speed_mps": r.cav_max_speed_mps, "reference_travel_time_s": t,
                     "mean_travel_time_s": t, "travel_time_change": 0.0, "iterations": 0,
                     "converged": True, "note": "reference"})
    table = pa.Table.from_pylist(rows, schema=catalog.normalisation.schema)
    catalog.normalisation.write_table(out_dir, table)
    traffic_stage.collect_scenarios(out_dir)
    return table.to_pandas()


def _check_energy_settings(wf: Workflow, out_dir: Path, rerun_stale: bool) -> None:
    """Refuse before the traffic stage runs when stored energy partitions were made under other
    energy settings (powertrains, rules, FMUs, code): otherwise new traffic would be written
    and the energy stage would stop afterwards."""
    ids = catalog.energy.list_partitions(out_dir)
    if rerun_stale or not ids:
        return
    want = energy_fp(wf, CycleRules.from_workflow(wf), "", {}, "").shared()
    for sid in ids:
        have = store.read_fingerprint(catalog.energy.partition_path(out_dir, sid))
        if have is None:
            continue  # reported by the energy stage with its full check
        have = dataclasses.replace(have.shared(), fmus={}, config={
            k: v for k, v in have.config.items() if k != "runner"})
        want_cmp = dataclasses.replace(want, config={
            k: v for k, v in want.config.items() if k != "runner"})
        if have != want_cmp:
            raise StaleError(f"{out_dir}: energy partitions (e.g. {sid}) were made with "
                             f"{describe_change(have, want_cmp)}; rerun with --rerun-stale "
                             f"to recompute the stale partitions, or choose a new --out")


def run_traffic_as_defined(wf: Workflow, out_dir: Path, workers: int | None = None,
                           progress: bool = True, scheduler: str | None = None,
                           rerun_stale: bool = False) -> pd.DataFrame:
    """The traffic stage as the workflow defines it, normalised when ``normalisation.enabled``;
    returns the grid's scenario table. ``pipeline run traffic`` and the study both call this:
    the traffic command used to skip the normalisation the workflow asks for, and the energy
    stage run after it then compared CAV and human fleets at different travel times."""
    check_window(wf)  # before the folder is created
    out_dir = store.resolve_out(out_dir, create=True)
    with store.output_lock(out_dir), cluster.session(scheduler, workers or wf.study.workers or None):
        if not wf.normalisation.enabled:
            return traffic_stage.run_traffic(wf, out_dir, workers, progress=progress,
                                             scheduler=scheduler, rerun_stale=rerun_stale)
        normalise_travel_times(wf, out_dir, workers, progress, scheduler, rerun_stale)
        return pd.read_parquet(catalog.scenarios.path(out_dir))


def run_study(wf: Workflow, out_dir: Path, scheduler: str | None = None,
              workers: int | None = None, progress: bool = True,
              rerun_stale: bool = False) -> Path:
    """Traffic (normalised if enabled), energy and report; returns the report index path.

    The folder's lock is held throughout; stored results are checked against this workflow
    before anything runs (see ``pipeline.provenance``)."""
    check_window(wf)
    out_dir = store.resolve_out(out_dir)
    # One cluster for both stages (and every normalisation batch): started once, closed at
    # the end, on every exit path.
    with store.output_lock(out_dir):
        _check_energy_settings(wf, out_dir, rerun_stale)
        with cluster.session(scheduler, workers or wf.study.workers or None):
            run_traffic_as_defined(wf, out_dir, workers, progress, scheduler, rerun_stale)
            run_energy(wf, out_dir, scheduler=scheduler, workers=workers, progress=progress,
                       rerun_stale=rerun_stale)
            # in the session too: the report's SUMO reference replays on the same cluster
            index = write_report(out_dir)
        record_report(out_dir)
        return index


def record_report(out_dir: Path) -> None:
    """The report's fingerprint (its input files' digests and the report code) in the manifest."""
    inputs = {}
    for name in (catalog.fleet.relpath, catalog.scenarios.relpath, catalog.normalisation.relpath,
                 catalog.sumo_emissions.relpath):  # the last: the report's SUMO reference
        path = Path(out_dir) / name  # keyed by file name in the manifest
        if path.exists():
            fp = store.read_fingerprint(path)
            inputs[name] = fp.digest if fp is not None else "none"
    catalog.update_manifest(out_dir, {catalog.report.relpath: Fingerprint(
        "report", code=code_version("report"), inputs=inputs)})
