"""The traffic stage's dask task: one scenario in a fresh process, answered as finished files.

libsumo holds one simulation per process, and a worker may run tasks in threads, so the task
(:func:`scenario_task`) starts a Python process of its own for the scenario
(:func:`pipeline.cluster.in_fresh_process`).
That process runs the scenario and encodes its trajectory partition, its vehicles partition (a
user's network) and its scenario row as the Parquet files the driver will store
(:mod:`pipeline.transport`); nothing is written under ``--out`` by a worker, so workers need
no view of the driver's disk, and a process of a dead run cannot write anything anywhere
that matters. The process:

* dies with its worker (``PR_SET_PDEATHSIG``);
* is killed by its task as soon as the task is no longer wanted (cancelled by the driver on a
  failure or an interruption, or released by the scheduler because its driver went away);
* works in the worker's scratch folder (:func:`pipeline.cluster.worker_scratch`), removed when
  the task ends;
* answers through a job file, as a pickle (the files, or the error as one line, an exit code
  and a traceback), never as a traceback on stderr.

A user's network and route files and a declared controller's ``.py`` file travel with the
task (``shipped_files``) and are written into the scratch folder, so the worker needs them no
more than the output folder.
"""

from __future__ import annotations

import dataclasses
import functools
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from pipeline import cluster, progress as watch
from pipeline.config import Workflow
from pipeline.errors import ExitCode, InputError, PipelineError
from pipeline.provenance import Fingerprint
from pipeline.schema import SCENARIO, VEHICLES
from pipeline.traffic import metrics
from pipeline.traffic.scenario import Scenario
from pipeline.transport import ShippedFile, encode_parquet

@dataclass(frozen=True)
class ScenarioFiles:
    """What one scenario made, as the bytes of the files the driver stores (fingerprinted)."""

    scenario_id: str
    trajectories: bytes
    vehicles: bytes | None  # a user's network only
    row_file: bytes
    row: dict  # the scenario row (progress line, scheduling statistics)

    @property
    def nbytes(self) -> int:
        return len(self.trajectories) + len(self.vehicles or b"") + len(self.row_file)


def vehicles_table(scenario_id: str, run) -> pa.Table:
    """Per-vehicle route facts of a network run (schema.VEHICLES)."""
    ids = list(run.control_volume_m)
    cv = [run.control_volume_m[v] for v in ids]
    return pa.Table.from_pydict({
        "scenario_id": [scenario_id] * len(ids), "vehicle_id": ids,
        "route_edges": [c[0] for c in cv], "route_length_m": [run.route_length_m[v] for v in ids],
        "cv_start_m": [c[1] for c in cv], "cv_end_m": [c[2] for c in cv]}, schema=VEHICLES)


def produce(wf: Workflow, sc: Scenario, fp: Fingerprint, progress=None) -> ScenarioFiles:
    """Run one scenario (in this process) and encode its files with fingerprint ``fp``;
    ``progress`` is the loop's simulated-time hook (``run_scenario``)."""
    from pipeline.traffic.sim import run_scenario

    run = run_scenario(wf, sc, progress=progress)
    traj = run.trajectory
    vehicles = None
    if getattr(run, "control_volume_m", None) is not None:  # a user's network
        vehicles = encode_parquet(vehicles_table(sc.scenario_id, run), fp, partition=True)
    row = metrics.scenario_row(run, traj.select(
        ["vehicle_id", "time_s", "position_m", "speed_mps", "accel_mps2", "driver", "controller",
         "qp_status", "edge_id", "lane_index"]).to_pandas(), wf)
    row["controller_time_s"] = run.controller_time_s
    row["steps"] = run.steps
    row["mpc_backend"] = run.mpc_backend or None  # which MPC backend ran; null without MPC
    row_file = encode_parquet(pa.Table.from_pylist([{k: row[k] for k in SCENARIO.names}],
                                                   schema=SCENARIO), fp)
    return ScenarioFiles(sc.scenario_id, encode_parquet(traj, fp, partition=True), vehicles,
                         row_file, {k: row[k] for k in SCENARIO.names})


def shipped_files(wf: Workflow) -> tuple[ShippedFile, ...]:
    """The files of the driver's disk a scenario needs, by value: a user's network and route
    files (none for the generated road) and the ``.py`` file of each declared controller the
    grid runs (``"file.py:Class"``; a ``"module:Class"`` must be installed on the workers).

    A controller file edited since the workflow was loaded is refused: its source hash is in
    the fingerprint the results will carry."""
    paths = [wf.road.network, *wf.road.routes] if wf.road.network else []
    files = [ShippedFile.read(p) for p in paths]
    for name in wf.study.cav_controllers:
        spec = wf.controllers.get(name)
        if spec is None or not spec.file:
            continue
        f = ShippedFile.read(spec.file)
        if f.sha256 != spec.source_sha256:
            raise InputError(f"{spec.file}: [controllers.{name}] changed since the workflow "
                             f"was loaded; run the command again")
        files.append(f)
    return tuple(files)


def _localise(wf: Workflow, files: tuple[ShippedFile, ...], root: Path) -> Workflow:
    """``wf`` with its road and controller files replaced by copies under ``root`` (same
    bytes, so the same digests ``road.files_sha256`` and ``source_sha256``, which the
    fingerprint holds)."""
    if not files:
        return wf
    where = {f.path: str(f.materialise(root)) for f in files}
    if wf.road.network:
        road = dataclasses.replace(wf.road, network=where[wf.road.network],
                                   routes=[where[r] for r in wf.road.routes])
        wf = dataclasses.replace(wf, road=road)
    controllers = {k: dataclasses.replace(s, file=where[s.file]) if s.file in where else s
                   for k, s in wf.controllers.items()}
    return dataclasses.replace(wf, controllers=controllers)


def _produce_here(wf: Workflow, sc: Scenario, fp: Fingerprint,
                  files: tuple[ShippedFile, ...]) -> ScenarioFiles:
    """In the scenario's process: its road files into the scratch folder, then the run, whose
    simulated time goes to a file there (relayed to the driver by the task)."""
    scratch = Path(tempfile.gettempdir())  # the job's folder (its TMPDIR)
    hook = watch.sim_time_writer(scratch / watch.SIM_FILE)
    return produce(_localise(wf, files, scratch / "inputs"), sc, fp, hook)


def failure(sc: Scenario, exc: BaseException, where: Path | str | None = None) -> tuple[str, int]:
    """One line and an exit code for a scenario that failed (``where``: the folder written)."""
    sid = sc.scenario_id
    if isinstance(exc, PipelineError):
        return f"traffic: scenario {sid}: {exc}", int(exc.exit_code)
    if isinstance(exc, OSError) and exc.errno is not None:
        place = exc.filename or where or "the worker's scratch folder"
        return (f"traffic: scenario {sid}: cannot write {place}: {exc.strerror}; free space "
                f"or fix the folder, or choose another --out (finished scenarios are kept)",
                int(ExitCode.INPUT))
    first = (str(exc).strip().splitlines() or [""])[0]
    return (f"traffic: scenario {sid} failed: {type(exc).__name__}: {first}",
            int(ExitCode.INTERNAL))


def scenario_task(wf: Workflow, sc: Scenario, fp: Fingerprint,
                  files: tuple[ShippedFile, ...] = (), token: str = "") -> ScenarioFiles:
    """The dask task of one scenario (see the module docstring); ``token``: the run's, naming
    the topic its simulated time is reported on (pipeline.progress)."""
    def relay(scratch: Path):
        return watch.Relay(scratch / watch.SIM_FILE, watch.topic(token), sc.scenario_id).poll

    return cluster.in_fresh_process(f"traffic: scenario {sc.scenario_id}", _produce_here,
                                    (wf, sc, fp, files), functools.partial(failure, sc),
                                    watcher=relay)
