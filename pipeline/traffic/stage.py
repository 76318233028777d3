"""The traffic stage: every scenario of a workflow through SUMO, in parallel, resumable.

A scenario is done when its row file ``scenarios/<id>.parquet`` exists; that file is written
(atomically) only after the scenario's trajectory partition, so a run killed at any point
restarts with every finished scenario skipped and every unfinished one redone from scratch.
Each scenario runs in a fresh worker process because libsumo holds one simulation per process.
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import store
from pipeline.config import Workflow
from pipeline.schema import SCENARIO
from pipeline.traffic import metrics
from pipeline.traffic.scenario import Scenario, scenarios_of


def _scenario_row_path(out_dir: Path, scenario_id: str) -> Path:
    return Path(out_dir) / "scenarios" / f"{scenario_id}.parquet"


def is_done(out_dir: Path, scenario_id: str) -> bool:
    return (_scenario_row_path(out_dir, scenario_id).exists()
            and store.has_partition(out_dir, "trajectories", scenario_id))


def run_one(wf: Workflow, sc: Scenario, out_dir: Path) -> dict:
    """Run one scenario and write its trajectory partition, then its scenario row."""
    from pipeline.traffic.sim import run_scenario

    run = run_scenario(wf, sc)
    traj = run.trajectory
    store.write_partition(out_dir, "trajectories", sc.scenario_id, traj)
    row = metrics.scenario_row(run, traj.select(
        ["vehicle_id", "time_s", "position_m", "speed_mps", "driver", "controller", "qp_status",
         "edge_id", "lane_index"]).to_pandas(), wf)
    row["controller_time_s"] = run.controller_time_s
    row["steps"] = run.steps
    store.write_table_atomic(pa.Table.from_pylist([{k: row[k] for k in SCENARIO.names}],
                                                  schema=SCENARIO),
                             _scenario_row_path(out_dir, sc.scenario_id))
    return row


def _run_one_isolated(wf: Workflow, sc: Scenario, out_dir: Path) -> dict:
    """``run_one`` in a child Python process: used on dask workers, whose processes may run
    several tasks at once in threads while libsumo holds one simulation per process."""
    import pickle
    import subprocess
    import tempfile

    with tempfile.NamedTemporaryFile(suffix=".pkl", delete=False) as f:
        pickle.dump((wf, sc, str(out_dir)), f)
    try:
        code = ("import pickle, sys; from pipeline.traffic.stage import run_one; "
                "wf, sc, out = pickle.load(open(sys.argv[1], 'rb')); "
                "pickle.dump(run_one(wf, sc, out), open(sys.argv[1], 'wb'))")
        proc = subprocess.run([sys.executable, "-c", code, f.name], capture_output=True,
                              text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"scenario {sc.scenario_id} failed:\n{proc.stderr[-4000:]}")
        with open(f.name, "rb") as g:
            return pickle.load(g)
    finally:
        Path(f.name).unlink(missing_ok=True)


def write_manifest(wf: Workflow, out_dir: Path, stage: str) -> None:
    path = Path(out_dir) / "manifest.json"
    manifest = store.read_json(path) if path.exists() else {}
    if manifest.get("config") not in (None, wf.to_dict()):
        # Same output folder, different study: resuming would mix results of two configs.
        raise RuntimeError(
            f"{path}: this output folder holds results of a different configuration; "
            f"use another --out or delete the folder")
    manifest.update({"config": wf.to_dict(), "workflow_file": wf.source,
                     "versions": store.versions(), "seeds": wf.study.seeds})
    manifest.setdefault("stages", {})[stage] = time.strftime("%Y-%m-%dT%H:%M:%S")
    store.write_json_atomic(manifest, path)


def collect_scenarios(out_dir: Path) -> pd.DataFrame:
    """Concatenate the per-scenario rows into ``scenarios.parquet`` and return them."""
    files = sorted((Path(out_dir) / "scenarios").glob("*.parquet"))
    tables = [pq.read_table(f, schema=SCENARIO) for f in files]
    table = pa.concat_tables(tables) if tables else SCENARIO.empty_table()
    store.write_table_atomic(table, Path(out_dir) / "scenarios.parquet")
    return table.to_pandas()


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_traffic(wf: Workflow, out_dir: Path, workers: int | None = None,
                scenarios: list[Scenario] | None = None, progress: bool = True,
                scheduler: str | None = None) -> pd.DataFrame:
    """Run (or resume) every scenario of ``wf`` and return the scenario table.

    ``scenarios`` overrides the workflow's grid (used by travel-time normalisation). With
    ``scheduler`` the scenarios run as tasks on that dask distributed cluster (each in its own
    child process on the worker); the workers must see ``out_dir`` under the same path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    store.remove_stale_temporaries(out_dir)
    write_manifest(wf, out_dir, "traffic")
    grid = scenarios if scenarios is not None else scenarios_of(wf)
    todo = [sc for sc in grid if not is_done(out_dir, sc.scenario_id)]
    n_all, n_skip = len(grid), len(grid) - len(todo)
    if progress:
        _say(f"traffic: {n_all} scenarios, {n_skip} already done, {len(todo)} to run "
             f"-> {out_dir}")
    workers = workers or wf.study.workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(todo) or 1))
    t0 = time.perf_counter()
    done = 0
    if todo and scheduler:
        from distributed import Client, as_completed

        with Client(scheduler) as client:
            futs = {client.submit(_run_one_isolated, wf, sc, out_dir, pure=False, retries=2): sc
                    for sc in todo}
            for fut in as_completed(futs):
                row = fut.result()
                done += 1
                if progress:
                    _say(f"  [{n_skip + done}/{n_all}] {futs[fut].scenario_id}: "
                         f"{row['supported_flow_vph']:.0f} veh/h supported, "
                         f"collisions {row['collisions']}, {row['wall_time_s']:.1f} s")
    elif todo:
        # max_tasks_per_child=1: a fresh process (and libsumo instance) per scenario.
        with ProcessPoolExecutor(max_workers=workers, max_tasks_per_child=1) as pool:
            futures = {pool.submit(run_one, wf, sc, out_dir): sc for sc in todo}
            try:
                pending = set(futures)
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        sc = futures[fut]
                        row = fut.result()  # a failed scenario stops the stage loudly
                        done += 1
                        if progress:
                            el = time.perf_counter() - t0
                            eta = el / done * (len(todo) - done)
                            _say(f"  [{n_skip + done}/{n_all}] {sc.scenario_id}: "
                                 f"{row['supported_flow_vph']:.0f} veh/h supported, "
                                 f"collisions {row['collisions']}, {row['wall_time_s']:.1f} s"
                                 f"  (elapsed {el:.0f} s, eta {eta:.0f} s)")
            except BaseException:
                # Interrupted (Ctrl-C, SIGTERM) or a scenario failed: stop the running SUMO
                # processes too, or they would finish (and write) after we return. Their
                # partial work is never visible: partitions appear only complete.
                for f in futures:
                    f.cancel()
                for proc in list(getattr(pool, "_processes", {}).values()):
                    proc.terminate()
                raise
    table = collect_scenarios(out_dir)
    ids = {sc.scenario_id for sc in grid}
    return table[table["scenario_id"].isin(ids)].reset_index(drop=True)
