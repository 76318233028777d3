"""The pipeline as Python functions: what the CLI does, for notebooks and scripts.

```python
from pipeline import api

wf = api.load_workflow("workflows/smoke.toml", ["study.duration_s=300"])
scenarios = api.run_traffic(wf, "runs/nb")           # DataFrame, one row per scenario
fleet = api.run_energy(wf, "runs/nb")                # DataFrame, one row per scenario x powertrain
index = api.run_study(wf, "runs/nb2")                # traffic + energy + report -> report index
energy = api.evaluate_traces(df, "ev")               # your own traces, in memory
```

``out`` may be an fsspec URL (``"s3://bucket/prefix"``; docs/howto/remote-output.md): the run
works on a local mirror of it, and the paths returned are the mirror's.

Every function takes a loaded :class:`~pipeline.config.Workflow`, a workflow file path, or
None (the defaults), and raises the CLI's errors (``pipeline.errors``: ``ConfigError`` for bad
input, ``StaleError``, ``LockedError``, ...; each has ``exit_code``) instead of exiting.
``docs/api.ipynb`` runs these (the test suite executes it).

Scripts and the spawn start method: the traffic stage starts a fresh process per scenario and
the energy stage a dask cluster, both with the *spawn* start method (the scenario process is
a fresh interpreter; the local dask cluster's workers are spawned, distributed's default). A spawned process
re-runs the parent's main script to rebuild its ``__main__``; a script that calls the stage at
top level, without ``if __name__ == "__main__":``, would then start the stage again in every
child, which Python refuses (``BrokenProcessPool``). The workers never need anything from the
user's ``__main__`` (they run ``pipeline`` functions on picklable records; a controller class
is loaded from its own file), so these functions hide the main script's path from
``multiprocessing`` while a stage runs (:func:`_main_not_reimported`): a plain script works with
or without the guard. Notebooks never had the problem (their ``__main__`` has no file).
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Iterator

import pandas as pd

from pipeline.config import Workflow
from pipeline.workflow import load_workflow
from pipeline.energy import oneoff
from pipeline.energy import stage as energy_stage
from pipeline.energy.sources import traces_from_frame
from pipeline import remote, study

__all__ = ["load_workflow", "run_traffic", "run_energy", "run_study", "evaluate_traces",
           "Workflow"]

WorkflowLike = Workflow | str | Path | None


def _wf(workflow: WorkflowLike, overrides=()) -> Workflow:
    if isinstance(workflow, Workflow):
        if overrides:
            raise TypeError("overrides apply to a workflow file; load_workflow(path, overrides)")
        return workflow
    return load_workflow(workflow, list(overrides))


def _out(wf: Workflow, out: str | Path | None) -> Path | str:
    """A local folder, or an fsspec URL (``s3://bucket/prefix``) run through its local mirror
    (pipeline/remote.py; the paths returned are then the mirror's)."""
    out = out if out is not None else wf.study.out
    return str(out) if remote.is_url(str(out)) else Path(out).expanduser()


@contextlib.contextmanager
def _main_not_reimported() -> Iterator[None]:
    """While the block runs, spawned processes do not re-run the main script (module doc).

    multiprocessing's spawn preparation re-imports ``__main__`` from ``__main__.__file__``
    (or by ``__spec__`` name for ``python -m``); without either it imports nothing, as for a
    notebook or ``python -c``. Both are put back afterwards."""
    main = sys.modules.get("__main__")
    if main is None or not (getattr(main, "__file__", None) or getattr(main, "__spec__", None)):
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__dict__["__spec__"] = None
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)


def run_traffic(workflow: WorkflowLike = None, out: str | Path | None = None, *,
                overrides=(), workers: int | None = None, progress: bool = False,
                scheduler: str | None = None, rerun_stale: bool = False) -> pd.DataFrame:
    """``pipeline run traffic``: every scenario through SUMO (normalised if the workflow says
    so); returns the scenario table (``schema.SCENARIO``) of the workflow's grid."""
    wf = _wf(workflow, overrides)
    with _main_not_reimported(), remote.output(_out(wf, out)) as local:
        return study.run_traffic_as_defined(wf, local, workers, progress, scheduler,
                                            rerun_stale)


def run_energy(workflow: WorkflowLike = None, out: str | Path | None = None, *,
               overrides=(), workers: int | None = None, progress: bool = False,
               scheduler: str | None = None, rerun_stale: bool = False) -> pd.DataFrame:
    """``pipeline run energy``: the trajectories in ``out`` through the powertrain FMUs (dask);
    returns the fleet table (one row per scenario x powertrain; ``status`` says whether any
    vehicle could be evaluated)."""
    wf = _wf(workflow, overrides)
    with _main_not_reimported(), remote.output(_out(wf, out), create=False) as local:
        return energy_stage.run_energy(wf, local, scheduler=scheduler, workers=workers,
                                       progress=progress, rerun_stale=rerun_stale)


def run_study(workflow: WorkflowLike = None, out: str | Path | None = None, *,
              overrides=(), workers: int | None = None, progress: bool = False,
              scheduler: str | None = None, rerun_stale: bool = False) -> Path:
    """``pipeline run study``: traffic, energy and report; returns the report index path."""
    wf = _wf(workflow, overrides)
    with _main_not_reimported(), remote.output(_out(wf, out)) as local:
        return study.run_study(wf, local, scheduler=scheduler, workers=workers,
                               progress=progress, rerun_stale=rerun_stale)


def evaluate_traces(df: pd.DataFrame, powertrain: str, workflow: WorkflowLike = None
                    ) -> pd.DataFrame:
    """Speed traces in memory through one powertrain, as ``pipeline energy cycle`` does.

    ``df`` has ``time_s`` and ``speed_mps`` (m/s), optionally ``vehicle_id`` (one trace per
    vehicle); traces are checked and resampled to ``road.step_s`` like a trace file. Returns
    one row per vehicle: ``vehicle_id``, ``status``, ``reason``, ``detail`` (the energy
    table's status columns: ok | unchecked | excluded | failed, the reason's label and its
    specifics, nulls for ok), ``distance_m``, ``fuel_l``, ``electricity_kwh``,
    ``fuel_l_per_100km``, ``electricity_kwh_per_100km``, ``soc_delta``,
    ``max_trace_error_mps``. Failed rows carry NaN figures; nothing is written to disk."""
    wf = _wf(workflow)
    traces, _ = traces_from_frame(pd.DataFrame(df), "<DataFrame>", "DataFrame",
                                   wf.road.step_s, "traces")
    results = oneoff.evaluate_traces(traces, powertrain, wf)
    rows = []
    for r in results:
        row = {k: getattr(r, k) for k in r.__dataclass_fields__}
        row["status"], row["reason"], row["detail"] = r.status.columns()
        rows.append(row)
    cols = ["vehicle_id", "status", "reason", "detail", "distance_m", "fuel_l", "electricity_kwh",
            "fuel_l_per_100km", "electricity_kwh_per_100km", "soc_delta",
            "max_trace_error_mps"]
    return pd.DataFrame(rows, columns=cols)
