"""The energy stage: every vehicle's drive cycle through every powertrain FMU, on dask.

``run_energy`` reads ``DIR/trajectories/``, writes ``DIR/energy/`` (``schema.ENERGY``, one row
per vehicle per powertrain, one partition per scenario) and ``DIR/fleet.parquet``
(:mod:`pipeline.energy.aggregate`).

How the work is cut and why
---------------------------
* A task is one scenario's chunk of ``energy.vehicles_per_task`` consecutive arrivals. The
  task gets only the scenario id and the chunk's vehicle ids, and reads its rows from the
  scenario's partition, so trajectories never travel through the scheduler and the driver never
  holds more than the id and time columns of one scenario. A worker reads the *whole* partition
  once, groups it by vehicle and keeps it for the scenario's next chunks (:func:`pipeline.energy.trajectories.scenario_rows`,
  one scenario per process; chunks are submitted in scenario order): trajectory row groups
  are large, so a filtered read per chunk decoded most of the file every time (measured on a
  1 h scenario of 2000 vehicles: 0.18 s for the whole file, 5 x 0.16 s filtered). Chunks of
  hundreds of vehicles keep dask's per-task overhead (~1 ms) negligible against the
  per-vehicle model time.
* The input checks run over a whole chunk in one numpy pass (:mod:`pipeline.energy.batch`);
  any vehicle with a flagged sample goes through ``build_cycle`` on its own, so its status is
  exactly the one that function gives. Rows are built in arrays, one table per chunk.
* Each worker process loads each FMU once (``_RUNNERS``, a per-process cache keyed by runner,
  FMU path and file mtime) and reuses the instance for every vehicle; the runner resets the
  model between cycles. Instances are never freed: fmpy's ``freeInstance`` unloads the shared
  library and re-instantiating afterwards crashes (docs/field-notes.md).
* Tasks are submitted with ``retries=3`` (re-run on an exception), and a worker that dies
  mid-task has its tasks rescheduled on the others by the scheduler (up to
  ``distributed.scheduler.allowed-failures`` deaths per task), so no vehicle is lost. A
  scenario's partition is written atomically by the driver (``store.write_partition``) only
  when all its chunks are back, after checking that it holds exactly vehicles x powertrains
  rows; a re-run skips scenarios whose partition exists and is newer than the trajectories.
* Bad trajectories never raise: :func:`pipeline.energy.cycle.build_cycle` checks each trace
  and returns a status, and a model error on one vehicle fails only that vehicle-powertrain
  row. A row is ``ok`` only if the model also followed the trace (``max_trace_error_mps`` at
  most ``energy.max_trace_error_mps``, else ``failed: trace not followed``); the statuses are
  those of :mod:`pipeline.energy.status`, counted per powertrain and reason in the summary line.
* Before a worker evaluates anything it runs each FMU once through its reference cycles
  (:func:`pipeline.fmus.check.check_fmu`, about 20 ms per worker for all three FMUs on top of
  loading them, which a worker does anyway); an FMU that does not load or does not
  reproduce ``vehicle_models/<name>/reference_results.csv`` raises ``FmuCheckError``, and the
  driver stops the run at once with that one line (``ExitCode.FMU_CHECK``): a broken binary
  would otherwise fail every row of its powertrain.

Cluster and file system
-----------------------
The tasks run on the engine of :mod:`pipeline.cluster`: a local cluster of ``workers`` (default:
one per core) single-threaded worker processes, shared with the traffic stage inside a study,
whose tasks read trajectories and FMUs by path (the driver's disk is theirs), or the cluster of
``scheduler``, whose workers need no view of the driver's disk: the FMUs are broadcast to them
once and each scenario's trajectory file is sent by value, a few scenarios per worker at a
time (``SHIPPED_PER_WORKER``), read in memory on the worker (:mod:`pipeline.transport`). Only
the driver writes under ``DIR``. Declared FMUs run in a host process per worker (:mod:`pipeline.energy.modelhost`)
so that ``energy.model_timeout_s`` can end a call that never returns. The code is split in
:mod:`pipeline.energy.worker` (the task), :mod:`pipeline.energy.plan` (what to run) and this
module (running and writing).

Reported per-100 km figures
---------------------------
``fuel_l_per_100km`` uses the SOC-corrected fuel (``fuel_soc_corrected_l``; equal to
``fuel_l`` for the CV, 0 for the EV), because for the charge-sustaining HEV the raw fuel hides a
small battery imbalance (docs/method.md section 6). ``electricity_kwh_per_100km`` is net battery energy.
"""

from __future__ import annotations

import os
import time
import uuid
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa

from pipeline import catalog, cluster, progress as watch, store
from pipeline.energy import status as st
from pipeline.energy.aggregate import write_fleet
from pipeline.energy.cycle import CycleRules
from pipeline.errors import CorruptPartitionError, ExitCode, FmuCheckError, PipelineError
from pipeline.provenance import Fingerprint, code_version
from pipeline.schema import ENERGY
from pipeline.energy.plan import (RECOMPUTE_HINT, check_inputs, default_fmu_paths,  # noqa: F401
                                  fingerprint, is_retryable, plan, plan_chunks,
                                  plan_powertrains)
from pipeline.energy.worker import DEFAULT_RUNNER, ChunkTask, Inputs, evaluate_chunk  # noqa: F401
from pipeline.ledger import ManifestBatch
from pipeline.transport import ShippedFile, on_cluster

_RETRIES = 3  # re-runs of a chunk that raised (a worker out of memory, a flaky file system)


def run_energy(wf, out_dir: Path, scheduler: str | None = None, workers: int | None = None,
               progress: bool = True, *, fmu_paths: dict[str, Path] | None = None,
               runner: str = DEFAULT_RUNNER, rerun_stale: bool = False) -> pd.DataFrame:
    """Evaluate every trajectory under ``out_dir`` with every powertrain; return the fleet table.

    ``scheduler`` is a dask scheduler address (else a local cluster of ``workers`` processes,
    default one per core). ``fmu_paths`` overrides the built FMUs (default:
    ``pipeline.fmus.ensure_built``); ``runner`` names the model class as ``module:Class`` and
    exists so that other model back-ends (or test doubles) can be plugged in.
    Holds the folder's lock; checks fingerprints first (``plan``). Raises after writing every
    complete scenario if some chunk kept failing (``CorruptPartitionError`` for a damaged
    trajectory file, which is moved to ``DIR/quarantine/``).
    """
    out_dir = store.resolve_out(out_dir, create=False)
    with store.output_lock(out_dir):
        return _run_energy(wf, out_dir, scheduler, workers, progress, fmu_paths, runner,
                           rerun_stale)


def _run_energy(wf, out_dir, scheduler, workers, progress, fmu_paths, runner, rerun_stale):
    scenario_ids = catalog.trajectories.list_partitions(out_dir)
    check_inputs(out_dir, scenario_ids)
    if not scenario_ids:
        raise FileNotFoundError(f"{catalog.trajectories.path(out_dir)}: no trajectory partitions "
                                f"(run the traffic stage first)")
    powertrains = list(wf.energy.powertrains)
    fmu_pairs, generic, declared = plan_powertrains(wf, powertrains, fmu_paths)
    todo, want, rules, upstream = plan(wf, out_dir, scenario_ids, fmu_pairs, runner,
                                       rerun_stale)
    catalog.remove_stale_temporaries(out_dir)
    m = catalog.read_manifest(out_dir)
    entries: dict[str, Fingerprint | None] = {
        k: None for k in m.get("partitions", {}) if k.startswith("energy/")}
    for sid in set(scenario_ids) - set(todo):
        entries[f"energy/scenario_id={sid}"] = want[sid]
    for sid, fp in upstream.items():  # a deleted manifest is rebuilt from the files
        entries[f"trajectories/scenario_id={sid}"] = fp
    stages = {**m.get("stages", {}), "energy": time.strftime("%Y-%m-%dT%H:%M:%S")}
    # The config of this run: its traffic keys agree with every trajectory's (checked above).
    catalog.update_manifest(out_dir, entries, stages=stages, config=wf.to_dict(),
                          workflow_file=wf.source, versions=store.versions())
    skipped = len(scenario_ids) - len(todo)
    if progress and skipped:
        watch.LOG.info(f"energy: {skipped} scenario(s) already done, skipped")

    if todo:
        _run_tasks(out_dir, todo, rules, fmu_pairs, runner, wf.energy.vehicles_per_task,
                   scheduler, workers, progress, want, generic, declared,
                   wf.energy.model_timeout_s)
    energy_fps = {s: want[s] for s in scenario_ids}
    fleet_fp = Fingerprint(catalog.fleet.name, code=code_version("fleet"),
                           inputs={s: fp.digest for s, fp in sorted(energy_fps.items())})
    fleet = write_fleet(out_dir, fingerprint=fleet_fp)
    catalog.update_manifest(out_dir, {catalog.fleet.relpath: fleet_fp})
    if progress and not fleet.empty:
        # Excluded and failed vehicles are counted per scenario in fleet.parquet; say it here
        # too, failures per powertrain and reason.
        statuses = catalog.energy.read_dataset(out_dir,
                                      columns=["powertrain", "status", "reason"])
        watch.LOG.info(st.summary_line(statuses, catalog.energy.path(out_dir)))
    return fleet


#: Scenarios whose inputs are on an external cluster at once (per worker), when they travel
#: by value: bounds the cluster's memory to a few partitions per worker.
SHIPPED_PER_WORKER = 2


def _run_tasks(out_dir: Path, scenario_ids: list[str], rules: dict[str, CycleRules],
               fmu_pairs: tuple[tuple[str, str], ...], runner: str, per_task: int,
               scheduler: str | None, workers: int | None, progress: bool,
               fingerprints: dict[str, Fingerprint],
               generic: tuple[tuple[str, Any], ...] = (),
               declared: tuple[str, ...] = (), model_timeout_s: float = 300.0) -> None:
    from dask.distributed import as_completed

    with cluster.client(scheduler, workers) as client, ManifestBatch(out_dir) as batch:
        # An external cluster's workers need not see the driver's disk: the FMUs and each
        # scenario's trajectory (and vehicles) file go to them by value (pipeline.transport).
        by_value = not cluster.is_local(client)
        run_token = uuid.uuid4().hex[:8]  # keys unique per run on a long-lived scheduler
        fmus = {}
        if by_value:
            paths = {p for _, p in fmu_pairs} | {spec.fmu for _, spec in generic}
            fmus = on_cluster(client, {p: ShippedFile.read(p) for p in sorted(paths)},
                              f"energy-{run_token}-fmus")
        futures: dict = {}
        pending: dict[str, int] = {}
        expected: dict[str, int] = {}
        results: dict[str, list[pa.Table]] = {}
        plans = {}
        n_evals = n_tasks = 0
        ac = as_completed()

        def submit(sid: str) -> None:
            shipped = None
            if by_value:
                veh = catalog.vehicles.partition_path(out_dir, sid)
                shipped = on_cluster(client, Inputs(
                    ShippedFile.read(catalog.trajectories.partition_path(out_dir, sid)),
                    ShippedFile.read(veh) if veh.exists() else None),
                    f"energy-{run_token}-{sid}-inputs")
            for k, chunk in enumerate(plans.pop(sid)):
                task = ChunkTask(str(out_dir.resolve()), sid, chunk.vehicle_ids, rules[sid],
                                 fmu_pairs, runner, chunk.time_window_s, generic, declared,
                                 model_timeout_s)
                fut = client.submit(evaluate_chunk, task, shipped, fmus,
                                    key=f"energy-{run_token}-{sid}-{k}",
                                    retries=_RETRIES, pure=False)
                futures[fut] = sid
                ac.add(fut)

        # Submitted scenario by scenario as each is planned, so the workers start on the first
        # while the driver plans the rest (planning reads every trajectory file's id and time
        # columns: 13 % of the default study's energy stage on 2 workers when it all came
        # first). dask favours earlier submissions, so scenarios complete (and are written and
        # freed) roughly in order. By value, only a few scenarios are in flight; the next is
        # submitted as one is written.
        window = (SHIPPED_PER_WORKER * cluster.n_workers(client) if by_value
                  else len(scenario_ids))
        queue = []
        for sid in scenario_ids:
            chunks, n_vehicles = plan_chunks(out_dir, sid, per_task)
            plans[sid] = chunks
            expected[sid] = n_vehicles * len(fmu_pairs)
            pending[sid] = len(chunks)
            results[sid] = []
            n_evals += expected[sid]
            n_tasks += len(chunks)
            if not chunks:  # a scenario without vehicles is done: an empty partition
                _write_scenario(out_dir, sid, [], 0, fingerprints[sid], batch)
                continue
            queue.append(sid)
            if len(queue) <= window:
                submit(sid)
        rest = iter(queue[window:])

        def next_scenario() -> None:
            sid = next(rest, None)
            if sid is not None:
                submit(sid)

        meter = watch.EnergyMeter(n_tasks, n_evals, progress, cluster.n_workers(client))
        try:
            damaged = _collect(client, ac, futures, pending, results, expected, fingerprints,
                               out_dir, meter, batch, next_scenario)
        finally:
            meter.close()
        if damaged is not None:  # a trajectory file: the traffic stage recomputes it
            err = store.corrupt(damaged.path, damaged.args[1], out_dir)
            raise store.MissingPartitionError(
                f"{err.path}: corrupt Parquet file ({damaged.args[1]}); moved to "
                f"{err.args[2]}; {RECOMPUTE_HINT} to recompute it, then the energy stage",
                ExitCode.CORRUPT)


def _collect(client, ac, futures: dict, pending: dict[str, int], results: dict[str, list],
             expected: dict[str, int], fingerprints: dict[str, Fingerprint], out_dir: Path,
             meter: watch.EnergyMeter, batch: ManifestBatch, next_scenario) -> CorruptPartitionError | None:
    """Take the chunks as they come back and write each scenario once all its chunks are in
    (then ``next_scenario()`` submits another, if any). The first chunk that failed on every
    retry cancels the rest and raises one line; a damaged trajectory file is returned (its
    scenario skipped) so the others still finish."""
    damaged: CorruptPartitionError | None = None
    for fut in ac:
        sid = futures.pop(fut)
        try:
            table = fut.result()
        except FmuCheckError:  # a worker's FMU check: nothing may be evaluated with it
            client.cancel(list(futures), force=True)
            raise
        except CorruptPartitionError as exc:  # keep going; the file is moved aside after
            damaged = damaged or exc
            pending[sid] = -1
            results.pop(sid, None)
            continue
        except Exception as exc:  # the chunk failed on every retry: the stage stops here
            client.cancel(list(futures), force=True)
            if isinstance(exc, PipelineError):
                raise
            first = (str(exc).strip().splitlines() or [""])[0]
            raise cluster.TaskFailed(
                f"energy: scenario {sid}: a chunk failed after {_RETRIES} retries: "
                f"{type(exc).__name__}: {first}; finished scenarios were written, run the "
                f"same command again to retry the rest", ExitCode.INTERNAL) from None
        finally:
            fut.release()
        if pending[sid] < 0:
            if not any(s == sid for s in futures.values()):
                next_scenario()
            continue
        results[sid].append(table)
        pending[sid] -= 1
        meter.update(table.num_rows)
        if pending[sid] == 0:
            _write_scenario(out_dir, sid, results.pop(sid), expected[sid], fingerprints[sid],
                            batch)
            next_scenario()
    return damaged


def _write_scenario(out_dir: Path, sid: str, tables: list[pa.Table], expected_rows: int,
                    fp: Fingerprint, batch: ManifestBatch) -> None:
    table = pa.concat_tables(tables) if tables else ENERGY.empty_table()
    # Reconciliation: rows out == vehicles in x powertrains, each pair exactly once.
    if table.num_rows != expected_rows:
        raise AssertionError(f"energy {sid}: {table.num_rows} rows, expected {expected_rows}")
    # (pandas, not an Arrow group_by: tables unpickled from workers have unaligned buffers,
    # which Arrow's query engine warns about on every call)
    if table.select(["vehicle_id", "powertrain"]).to_pandas().duplicated().any():
        raise AssertionError(f"energy {sid}: duplicated (vehicle, powertrain) rows")
    table = table.sort_by([("vehicle_id", "ascending"), ("powertrain", "ascending")])
    catalog.energy.write_partition(out_dir, sid, table, fp)
    batch.add({f"energy/scenario_id={sid}": fp})
