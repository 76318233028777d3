"""Dataset I/O at the edges: atomic Parquet partitions, manifests and resume bookkeeping.

A partition is written to a temporary file in its final directory and renamed into place, so
a partition file that exists is complete: a run killed mid-write leaves at most a ``.tmp`` file,
which the next run removes. "Is this unit of work done?" is answered by the partition's
existence alone, which is what makes resume exact (no missing, no duplicated rows).

Layout under an output folder ``DIR``::

    DIR/manifest.json                          resolved config, versions, seed
    DIR/trajectories/scenario_id=<id>/part-0.parquet
    DIR/scenarios/<id>.parquet                 one row per finished scenario
    DIR/scenarios.parquet                      all finished scenarios (rebuilt at stage end)
    DIR/energy/scenario_id=<id>/part-0.parquet
    DIR/fleet.parquet
"""

from __future__ import annotations

import json
import os
import platform
import uuid
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

PART_NAME = "part-0.parquet"


def partition_dir(root: Path, dataset: str, scenario_id: str) -> Path:
    return Path(root) / dataset / f"scenario_id={scenario_id}"


def partition_path(root: Path, dataset: str, scenario_id: str) -> Path:
    return partition_dir(root, dataset, scenario_id) / PART_NAME


def write_table_atomic(table: pa.Table, path: Path) -> None:
    """Write ``table`` to ``path`` so that the file either exists complete or not at all."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_partition(root: Path, dataset: str, scenario_id: str, table: pa.Table) -> Path:
    """Atomically write one scenario's partition of ``dataset``.

    The partition column is carried by the directory name (hive style), so it is dropped from
    the file to avoid a type clash between the directory key and the column on read.
    """
    if "scenario_id" in table.column_names:
        table = table.drop_columns(["scenario_id"])
    path = partition_path(root, dataset, scenario_id)
    write_table_atomic(table, path)
    return path


def remove_stale_temporaries(root: Path) -> int:
    """Delete ``.tmp`` files left by an interrupted run; returns how many were removed."""
    n = 0
    for tmp in Path(root).rglob(".*.tmp"):
        tmp.unlink(missing_ok=True)
        n += 1
    return n


def has_partition(root: Path, dataset: str, scenario_id: str) -> bool:
    return partition_path(root, dataset, scenario_id).exists()


def read_dataset(root: Path, dataset: str, columns: list[str] | None = None,
                 filter_expr: Any = None) -> pd.DataFrame:
    """Read a hive-partitioned dataset (``scenario_id`` restored as a string column)."""
    path = Path(root) / dataset
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset (run the stage that writes it first)")
    part = ds.partitioning(pa.schema([("scenario_id", pa.string())]), flavor="hive")
    dset = ds.dataset(path, format="parquet", partitioning=part,
                      exclude_invalid_files=False, ignore_prefixes=[".", "_"])
    return dset.to_table(columns=columns, filter=filter_expr).to_pandas()


def read_partition(root: Path, dataset: str, scenario_id: str,
                   columns: list[str] | None = None) -> pd.DataFrame:
    # partitioning=None: the directory name is not parsed (the id is known, added below)
    df = pq.read_table(partition_path(root, dataset, scenario_id), columns=columns,
                       partitioning=None).to_pandas()
    if columns is None or "scenario_id" in columns:
        df.insert(0, "scenario_id", scenario_id)
    return df


def list_partitions(root: Path, dataset: str) -> list[str]:
    """Scenario ids with a complete partition of ``dataset``, sorted."""
    path = Path(root) / dataset
    if not path.exists():
        return []
    return sorted(
        d.name.split("=", 1)[1]
        for d in path.iterdir()
        if d.is_dir() and d.name.startswith("scenario_id=") and (d / PART_NAME).exists()
    )


def versions() -> dict[str, str]:
    """Versions of the components that determine results, for the manifest."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("cav-energy-pipeline", "libsumo", "osqp", "fmpy", "numpy", "pandas", "pyarrow",
                "dask", "distributed"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def write_json_atomic(obj: Any, path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


def read_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())
