"""The traffic stage: every scenario of a workflow through SUMO, in parallel, resumable.

A scenario is done when its row file ``scenarios/<id>.parquet`` exists; that file is written
(atomically) only after the scenario's trajectory partition, so a run killed at any point
restarts with every finished scenario skipped and every unfinished one redone from scratch.
Each scenario is a dask task (:mod:`pipeline.traffic.task`) that runs it in a fresh Python
process and answers with the bytes of its files; only this driver, which holds the folder's
lock, writes them (:func:`store_files`), so workers need no view of ``--out`` and nothing of a
dead run can be written after its driver is gone. Manifest entries are batched
(:mod:`pipeline.ledger`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import pandas as pd
import pyarrow as pa

from pipeline import catalog, cluster, progress as watch, store
from pipeline.config import Workflow
from pipeline.errors import CorruptPartitionError, ExitCode, PipelineError, StaleError
from pipeline.provenance import (Fingerprint, code_version, config_keys, describe_change,
                                 git_describe)
from pipeline.ledger import ManifestBatch
from pipeline.schema import SCENARIO
from pipeline.traffic import cost
from pipeline.traffic.scenario import Scenario, scenarios_of
from pipeline.traffic.task import (ScenarioFiles, failure, produce, shipped_files,  # noqa: F401
                                   scenario_task, vehicles_table)
from pipeline.transport import on_cluster, write_encoded


@dataclasses.dataclass(frozen=True)
class Trial(Scenario):
    """A normalisation trial (pipeline/study.py): a grid scenario at a candidate CAV speed
    (speed in the id). Defined with the stage, which rebuilds trials from their fingerprints."""

    @property
    def scenario_id(self) -> str:
        return f"{super().scenario_id}_v{self.cav_max_speed_mps:.3f}"


def fingerprint(wf: Workflow, sc: Scenario) -> Fingerprint:
    """What determines a scenario's trajectories and scenario row (one SUMO run makes both).

    A normalisation trial has the fingerprint of the grid scenario it would be accepted as (the
    same fields, the candidate speed among them): its trajectory file is then stored once and
    linked into the main dataset unchanged, footer included (issue 23.5; pipeline/study.py)."""
    grid = Scenario(**dataclasses.asdict(sc))
    return Fingerprint(catalog.trajectories.name, config=config_keys(wf, "traffic"),
                       scenario={**dataclasses.asdict(grid), "scenario_id": grid.scenario_id,
                                 "kind": "Scenario"},
                       code=code_version("traffic"))


def is_done(out_dir: Path, scenario_id: str) -> bool:
    return (catalog.scenario_rows.path(out_dir, scenario_id).exists()
            and catalog.trajectories.has_partition(out_dir, scenario_id))


def store_files(out_dir: Path, files: ScenarioFiles, fp: Fingerprint) -> dict[str, str]:
    """Write a scenario's files (made by a worker, :mod:`pipeline.traffic.task`) under
    ``out_dir``: the trajectory partition (and vehicles partition) first, the scenario row last,
    so that a row file means a finished scenario. Returns their content digests."""
    sid = files.scenario_id
    traj = catalog.trajectories.partition_path(out_dir, sid)
    row = catalog.scenario_rows.path(out_dir, sid)
    sums = {str(traj.relative_to(out_dir)): write_encoded(files.trajectories, traj, fp)}
    if files.vehicles is not None:
        write_encoded(files.vehicles, catalog.vehicles.partition_path(out_dir, sid), fp)
    sums[str(row.relative_to(out_dir))] = write_encoded(files.row_file, row, fp)
    return sums


def run_one(wf: Workflow, sc: Scenario, out_dir: Path, fp: Fingerprint | None = None,
            progress=None) -> dict:
    """Run one scenario in this process and store its files under ``out_dir`` (benchmarks,
    notebooks); returns its scenario row. ``progress``: the loop's simulated-time hook."""
    fp = fp or fingerprint(wf, sc)
    files = produce(wf, sc, fp, progress)
    store_files(Path(out_dir), files, fp)
    return files.row


def _stored(out_dir: Path, sid: str) -> tuple[bool, list[Fingerprint | None]]:
    """Whether any file of scenario ``sid`` exists, and the fingerprints of those that do.
    A damaged footer quarantines the file (it is then simply missing: recomputed here)."""
    found, fps = False, []
    for path in (catalog.trajectories.partition_path(out_dir, sid),
                 catalog.scenario_rows.path(out_dir, sid)):
        if not path.exists():
            continue
        found = True
        try:
            fps.append(store.read_fingerprint(path))
        except CorruptPartitionError as e:
            _say(f"traffic: warning: {e}")
            found = False  # recomputed below
    return found, fps


def _rebuild_scenario(fp: Fingerprint, sid: str) -> Scenario | None:
    """The scenario a stored partition ``sid`` was made for, from its fingerprint: a grid
    point, or the trial of one whose id the partition has (trials share their grid point's
    fingerprint)."""
    fields = {f.name for f in dataclasses.fields(Scenario)}
    kwargs = {k: v for k, v in fp.scenario.items() if k in fields}
    if set(kwargs) != fields:
        return None
    trial = Trial(**kwargs)
    return trial if sid == trial.scenario_id else Scenario(**kwargs)


def plan(wf: Workflow, out_dir: Path, grid: list[Scenario],
         rerun_stale: bool = False) -> tuple[list[Scenario], dict[str, Fingerprint]]:
    """Which scenarios to run; raises ``StaleError`` (nothing written) when the folder holds
    scenarios made under other settings and ``rerun_stale`` is off.

    Every stored scenario of the folder is checked, not only this grid's: a finished
    scenario of another grid is kept only if it shares this run's settings, so the folder never
    mixes settings. Returns (scenarios to run, fingerprints of every stored scenario)."""
    out_dir = Path(out_dir)
    ids = set(catalog.trajectories.list_partitions(out_dir))
    ids |= {p.stem for p in catalog.scenario_rows.path(out_dir).glob("*.parquet")}
    by_id = {sc.scenario_id: sc for sc in grid}
    shared = catalog.trajectories_shared(wf)
    # stale entries: (id, stored fp, expected fp, the scenario to rerun)
    todo, done, stale, stored = [], {}, [], {}
    manifest = catalog.read_manifest(out_dir)
    for sid in sorted(ids | set(by_id)):
        found, fps = _stored(out_dir, sid) if sid in ids else (False, [])
        if found and fps and all(f is not None and f == fps[0] for f in fps) \
                and _edited(out_dir, sid, manifest):
            # Its fingerprint is intact (pyarrow keeps the footer's metadata on a rewrite) but
            # the bytes are not those written: changed in place, or damaged (then moved aside
            # and simply recomputed, like a damaged footer).
            if _damaged(out_dir, sid):
                found = False
            else:
                stale.append((sid, "edited", None, by_id.get(sid) or _rebuild_scenario(fps[0], sid)))
                continue
        want = fingerprint(wf, by_id[sid]) if sid in by_id else None
        if not found:
            if want is not None:
                todo.append(by_id[sid])
            continue
        have = next((f for f in fps if f is not None), None)
        if have is not None:
            stored[sid] = have
        if any(f is None for f in fps) or any(f != fps[0] for f in fps):
            have = None  # written without a fingerprint, or row and trajectories disagree
        if want is None:  # a scenario of another grid in this folder
            if have is not None and have.shared() == shared:
                done[sid] = have
                continue
            stale.append((sid, have and have.shared(), shared,
                          _rebuild_scenario(have, sid) if have else None))
        elif have == want:
            if is_done(out_dir, sid):
                done[sid] = have
            else:
                todo.append(by_id[sid])  # killed between trajectories and scenario row
        elif have is not None and have.shared() == shared and not is_done(out_dir, sid):
            todo.append(by_id[sid])
        else:
            stale.append((sid, have, want, by_id[sid]))
    if stale and not rerun_stale:
        sid, have, want, _ = stale[0]
        if have == "edited":
            why = ("were changed after they were written (content digest differs from "
                   "manifest.json)")
        elif have is not None:
            why = f"were made with {describe_change(have, want)}"
        else:
            why = "were made without a fingerprint (another version or tool)"
        raise StaleError(f"{out_dir}: traffic partitions (e.g. {sid}) {why}; rerun with "
                         f"--rerun-stale to recompute the {len(stale)} stale partition(s), "
                         f"or choose a new --out")
    for sid, _, _, sc in stale:
        if sc is None:
            raise StaleError(f"{out_dir}: trajectories/scenario_id={sid} has no usable "
                             f"fingerprint and is not in this workflow's grid, so it cannot be "
                             f"recomputed; move it out of the folder or choose a new --out")
        todo.append(sc)
    return todo, stored


def write_manifest(wf: Workflow, out_dir: Path, stage: str,
                   partitions: dict[str, Fingerprint] | None = None,
                   adopt: dict[str, Fingerprint] | None = None) -> None:
    """The resolved config of this run (the MPC's settings as the controller uses them
    included), versions, and the fingerprint of every partition.

    With ``partitions`` given, the traffic entries are replaced by exactly these (what is on
    disk now), so entries of quarantined or vanished files do not linger. Scenarios of
    ``adopt`` whose digests the manifest lacks (written just before a crash, see
    :mod:`pipeline.ledger`) get them now."""
    m = catalog.read_manifest(out_dir)
    sums = m.get("checksums", {})
    fresh = {}
    for sid in adopt or {}:
        if is_done(out_dir, sid) and str(catalog.scenario_rows.path(out_dir, sid)
                                         .relative_to(out_dir)) not in sums:
            fresh.update(checksums_of(out_dir, sid))
    if partitions is not None:
        gone = {k: None for k in m.get("partitions", {})
                if k.startswith((f"{catalog.trajectories.relpath}/", f"{catalog.scenario_rows.relpath}/"))
                and k not in partitions}
        partitions = {**gone, **partitions}
    stages = {**m.get("stages", {}), stage: time.strftime("%Y-%m-%dT%H:%M:%S")}
    catalog.update_manifest(out_dir, partitions, checksums=fresh, config=wf.to_dict(),
                          workflow_file=wf.source, mpc_settings=resolved_mpc_settings(wf),
                          versions={**store.versions(), "git": git_describe()},
                          seeds=wf.study.seeds, stages=stages)


def resolved_mpc_settings(wf: Workflow) -> dict:
    """The MPC's settings as the controller builds them from the workflow (defaults, the
    vehicle and road sections, the [mpc] table), JSON-ready (issue 21.5)."""
    from pipeline.control.mpc.settings import MPCSettings

    return json.loads(json.dumps(dataclasses.asdict(MPCSettings.from_workflow(wf)),
                                 default=str))


def checksums_of(out_dir: Path, sid: str) -> dict[str, str]:
    """Content digests of a scenario's trajectory partition and row file, for the manifest."""
    row = catalog.scenario_rows.path(out_dir, sid)
    return {**store.partition_checksum(out_dir, catalog.trajectories.relpath, sid),
            str(row.relative_to(out_dir)): store.content_digest(row)}


def _edited(out_dir: Path, sid: str, manifest: dict) -> bool:
    """Whether a stored scenario's files differ from the bytes recorded when written."""
    sums = manifest.get("checksums", {})
    for path in (catalog.trajectories.partition_path(out_dir, sid),
                 catalog.scenario_rows.path(out_dir, sid)):
        want = sums.get(str(path.relative_to(out_dir)))
        if want is not None and path.exists() and store.content_digest(path) != want:
            return True
    return False


def _damaged(out_dir: Path, sid: str) -> bool:
    """Whether a scenario's files fail their page checksums; a damaged one is quarantined."""
    bad = False
    for path in (catalog.trajectories.partition_path(out_dir, sid),
                 catalog.scenario_rows.path(out_dir, sid)):
        if path.exists() and (why := store.verify_file(path)) is not None:
            _say(f"traffic: warning: {store.corrupt(path, why, out_dir)}")
            bad = True
    return bad


def partition_entries(sid: str, fp: Fingerprint) -> dict[str, Fingerprint]:
    """The manifest entries of scenario ``sid``'s trajectories and scenario row."""
    return {catalog.trajectories.manifest_key(sid): fp, catalog.scenario_rows.manifest_key(sid): fp}


def collect_scenarios(out_dir: Path) -> pd.DataFrame:
    """Concatenate the per-scenario rows into ``scenarios.parquet`` and return them."""
    files = sorted(catalog.scenario_rows.path(out_dir).glob("*.parquet"))
    tables = [store.read_table(f, out_dir, schema=SCENARIO) for f in files]
    table = pa.concat_tables(tables) if tables else SCENARIO.empty_table()
    table = table.replace_schema_metadata(None)
    inputs = {f.stem: (fp.digest if (fp := store.read_fingerprint(f, out_dir)) else "none")
              for f in files}
    catalog.scenarios.write_table(out_dir, table,
                                  Fingerprint(catalog.scenarios.name, inputs=inputs))
    return table.to_pandas()


def _say(msg: str) -> None:
    watch.LOG.warning(msg)


def run_traffic(wf: Workflow, out_dir: Path, workers: int | None = None,
                scenarios: list[Scenario] | None = None, progress: bool = True,
                scheduler: str | None = None, rerun_stale: bool = False) -> pd.DataFrame:
    """Run (or resume) every scenario of ``wf`` and return the scenario table.

    Every scenario is a task of the engine of :mod:`pipeline.cluster` (a local cluster of
    ``workers`` processes, default one per core, or ``scheduler``'s cluster, whose workers need
    not see ``out_dir``); each runs in a fresh process of its own. The first
    failing scenario stops the stage (``cluster.TaskFailed``: one line, its exit code).

    Holds the folder's lock; checks every stored scenario's fingerprint first (``plan``:
    stale ones raise ``StaleError`` unless ``rerun_stale``).

    ``scenarios`` overrides the workflow's grid (used by travel-time normalisation)."""
    out_dir = store.resolve_out(out_dir)
    with store.output_lock(out_dir):
        return _run_traffic(wf, out_dir, workers, scenarios, progress, scheduler, rerun_stale)


def _run_on(client, wf, out_dir: Path, todo: list[Scenario], n_skip: int, n_all: int,
            progress: bool, finished_one) -> None:
    """Submit every scenario as a dask task and wait; the first failure cancels the rest and
    raises its one line (finished scenarios are kept: each was stored as it came back).
    The display (:class:`pipeline.progress.TrafficWatch`) gives the cost model's ETA first."""
    from distributed import wait

    token = store.lock_token(out_dir)
    # A user's network and controller file, by value: workers need not see the driver's disk.
    files = shipped_files(wf)
    if files and not cluster.is_local(client):
        files = on_cluster(client, files, f"traffic-{token[:8]}-input-files")
    workers = min(len(todo), cluster.n_workers(client))
    expected = {sc.scenario_id: cost.expected_wall_s(wf, sc) for sc in todo}
    sims = watch.SimTimes(client, watch.topic(token)) if progress else None
    display = watch.TrafficWatch(expected, workers, cost.simulated_s(wf), progress, sims)
    # retries=0: a scenario's failure is deterministic (bad input, a full disk); a worker that
    # dies is handled by the scheduler (its tasks are rescheduled), not by retries.
    futures = {client.submit(scenario_task, wf, sc, fingerprint(wf, sc), files, token,
                             pure=False,
                             key=f"traffic-{token[:8]}-{sc.scenario_id}"): sc for sc in todo}
    done = 0
    pending = set(futures)
    try:
        while pending:
            try:
                finished, pending = wait(pending, timeout=watch.REFRESH_S,
                                         return_when="FIRST_COMPLETED")
            except TimeoutError:  # distributed's wait raises (concurrent.futures' returns)
                finished = set()
            display.tick()
            for fut in finished:
                sc = futures[fut]
                if fut.status != "finished":
                    exc = fut.exception()
                    if isinstance(exc, PipelineError):
                        raise exc
                    raise cluster.TaskFailed(f"traffic: scenario {sc.scenario_id} failed: "
                                             f"{type(exc).__name__}: {exc}", ExitCode.INTERNAL)
                made = fut.result()
                fut.release()
                try:
                    finished_one(sc, made)
                except OSError as exc:  # the driver's own write: a full disk, a blocked path
                    line, code = failure(sc, exc, out_dir)
                    raise cluster.TaskFailed(line, code) from None
                done += 1
                display.finished(sc.scenario_id, made.row, f"{n_skip + done}/{n_all}")
    finally:
        display.close()
        # Failed or interrupted: nothing more may start, and running scenario processes are
        # killed by their tasks within cluster.POLL_S of the cancel (they never write anything).
        if pending:
            client.cancel(list(pending), force=True)


def _run_traffic(wf, out_dir, workers, scenarios, progress, scheduler, rerun_stale):
    grid = scenarios if scenarios is not None else scenarios_of(wf)
    todo, stored = plan(wf, out_dir, grid, rerun_stale)  # before anything is written
    catalog.remove_stale_temporaries(out_dir)
    entries: dict[str, Fingerprint] = {}
    for sid, fp in stored.items():
        entries.update(partition_entries(sid, fp))
    write_manifest(wf, out_dir, "traffic", entries, adopt=stored)
    grid_ids = {sc.scenario_id for sc in grid}
    n_all = len(grid)
    n_skip = n_all - sum(sc.scenario_id in grid_ids for sc in todo)
    if progress:
        watch.LOG.info(f"traffic: {n_all} scenarios, {n_skip} already done, {len(todo)} to "
                       f"run -> {out_dir}")

    # Longest first, so that no costly scenario is left running alone on one core at the end
    # of a batch (each normalisation iteration is a batch). Only the order changes: every
    # scenario is independent and deterministic, so results are the same.
    todo = sorted(todo, key=cost.expected_cost, reverse=True)
    if todo:
        n = workers or wf.study.workers or os.cpu_count() or 1
        with ManifestBatch(out_dir, len(entries)) as batch, \
                cluster.client(scheduler, min(n, len(todo))) as client:
            def finished_one(sc: Scenario, made: ScenarioFiles) -> None:
                fp = fingerprint(wf, sc)
                batch.add(partition_entries(sc.scenario_id, fp), store_files(out_dir, made, fp))

            _run_on(client, wf, out_dir, todo, n_skip, n_all, progress, finished_one)
    table = collect_scenarios(out_dir)
    ids = {sc.scenario_id for sc in grid}
    return table[table["scenario_id"].isin(ids)].reset_index(drop=True)
