"""Every dataset of an output folder by name: where it lives, its schema, how to read and write it.

The stages and the report meet only through these datasets; no other module spells a dataset's
path. The file mechanics (atomic writes, checksums, fingerprints in the metadata) are
``pipeline.store``'s; this module says which file is which, and keeps the folder's manifest
(``read_manifest``, ``update_manifest``, ``check_content``). Layout of ``DIR`` (``--out``):

    trajectories/scenario_id=<id>/part-0.parquet   TRAJECTORY, one partition per scenario
    vehicles/scenario_id=<id>/part-0.parquet       VEHICLES: route and control volume per vehicle
    scenarios/<id>.parquet                         SCENARIO: one row per finished scenario
    scenarios.parquet                              SCENARIO: all of them (rebuilt at stage end)
    energy/scenario_id=<id>/part-0.parquet         ENERGY, one partition per scenario
    fleet.parquet                                  fleet totals per scenario and powertrain
    normalisation.parquet                          NORMALISATION: the travel-time search result
    sumo_emissions.parquet                         SUMO_EMISSIONS: the report's SUMO reference
    normalisation/                                 the search's trial runs (an output folder)
    manifest.json                                  resolved config, versions, fingerprints
    report/                                        figures and tables
    plots/                                         per-scenario plots (``pipeline plot``)
    fcd/<id>.fcd.xml                               FCD exports (``pipeline export fcd``)

Use: ``catalog.trajectories.read_partition(out_dir, scenario_id)``,
``catalog.scenarios.path(out_dir)``, ``catalog.read_scenarios(out_dir)``.
"""

from __future__ import annotations

import enum
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import schema, store
from pipeline.errors import ExitCode, StaleError
from pipeline.provenance import Fingerprint, code_version, config_keys


class Layout(enum.Enum):
    PARTITIONED = "partitioned"  # <name>/scenario_id=<id>/part-0.parquet
    ROWS = "rows"                # <folder>/<id>.parquet, one small table per scenario
    TABLE = "table"              # one Parquet file
    JSON = "json"                # one JSON file
    FOLDER = "folder"            # a folder of files (or an output folder of its own)


@dataclass(frozen=True)
class Dataset:
    """One dataset of an output folder; ``relpath`` is relative to the folder."""

    name: str
    relpath: str
    layout: Layout
    schema: pa.Schema | None
    doc: str

    def path(self, out_dir: Path, scenario_id: str | None = None) -> Path:
        """The file or folder; with ``scenario_id`` the scenario's file (partitioned or rows)."""
        if scenario_id is None:
            return Path(out_dir) / self.relpath
        if self.layout is Layout.PARTITIONED:
            return store.partition_path(out_dir, self.relpath, scenario_id)
        if self.layout is Layout.ROWS:
            return Path(out_dir) / self.relpath / f"{scenario_id}.parquet"
        raise TypeError(f"dataset {self.name!r} has no per-scenario files")

    def exists(self, out_dir: Path) -> bool:
        return self.path(out_dir).exists()

    def manifest_key(self, scenario_id: str) -> str:
        """The key of a scenario's file in ``manifest.json`` (``partitions``)."""
        if self.layout is Layout.PARTITIONED:
            return f"{self.relpath}/scenario_id={scenario_id}"
        if self.layout is Layout.ROWS:
            return f"{self.relpath}/{scenario_id}.parquet"
        raise TypeError(f"dataset {self.name!r} has no per-scenario files")

    # -- partitioned datasets (store's partition mechanics, named by this dataset)
    def partition_path(self, out_dir: Path, scenario_id: str) -> Path:
        return store.partition_path(out_dir, self._partitioned(), scenario_id)

    def has_partition(self, out_dir: Path, scenario_id: str) -> bool:
        return store.has_partition(out_dir, self._partitioned(), scenario_id)

    def list_partitions(self, out_dir: Path) -> list[str]:
        return store.list_partitions(out_dir, self._partitioned())

    def write_partition(self, out_dir: Path, scenario_id: str, table: pa.Table,
                        fingerprint: Fingerprint | None = None) -> Path:
        return store.write_partition(out_dir, self._partitioned(), scenario_id, table, fingerprint)

    def read_partition(self, out_dir: Path, scenario_id: str, **kwargs):
        return store.read_partition(out_dir, self._partitioned(), scenario_id, **kwargs)

    def read_dataset(self, out_dir: Path, **kwargs):
        """The whole dataset as a DataFrame; a partition of another layout (an older version's
        file) is refused first (:meth:`check_format`)."""
        for sid in self.list_partitions(out_dir):
            self.check_format(self.partition_path(out_dir, sid))
        return store.read_dataset(out_dir, self._partitioned(), **kwargs)

    def read_table(self, out_dir: Path):
        """A single-table dataset as a DataFrame (None when the file does not exist); a file of
        another layout is refused first (:meth:`check_format`)."""
        path = self.path(out_dir)
        if not path.exists():
            return None
        self.check_format(path)
        return store.read_table(path).to_pandas()

    def check_format(self, path: Path) -> None:
        """Raise :class:`StaleError` (exit 5) naming ``path`` and the command that rewrites it
        when the file lacks a column of this version's layout (:data:`LAYOUT_MARKERS`): a file
        written by an older version of the pipeline, e.g. an energy table from before issue
        21.5, whose ``status`` held ``failed: <reason>`` text without ``reason`` and
        ``detail`` columns. Other columns are the readers' business (a reader asks for the
        columns it needs, and pyarrow names a missing one)."""
        markers = LAYOUT_MARKERS.get(self.name)
        if not markers:
            return
        try:
            names = set(pq.read_schema(path).names)
        except Exception:  # noqa: BLE001 - a damaged footer: the reader quarantines it
            if store.verify_file(path) is not None:
                return
            raise
        missing = [c for c in markers if c not in names]
        if missing:
            raise StaleError(f"{path}: written by an older version of the pipeline (no column "
                             f"{', '.join(missing)}; pipeline.schema.{self.schema_name} has "
                             f"them); {RECOMPUTE[self.name]}")

    @property
    def schema_name(self) -> str:
        return {"trajectories": "TRAJECTORY", "scenario_rows": "SCENARIO",
                "scenarios": "SCENARIO"}.get(self.name, self.name.upper())

    def _partitioned(self) -> str:
        if self.layout is not Layout.PARTITIONED:
            raise TypeError(f"dataset {self.name!r} is not partitioned by scenario")
        return self.relpath

    # -- single files
    def write_table(self, out_dir: Path, table: pa.Table,
                    fingerprint: Fingerprint | None = None) -> Path:
        if self.layout is not Layout.TABLE:
            raise TypeError(f"dataset {self.name!r} is not a single table")
        path = self.path(out_dir)
        store.write_table_atomic(table, path, fingerprint)
        return path


trajectories = Dataset("trajectories", "trajectories", Layout.PARTITIONED, schema.TRAJECTORY,
                       "one row per vehicle per simulation step")
vehicles = Dataset("vehicles", "vehicles", Layout.PARTITIONED, schema.VEHICLES,
                   "route and control volume per vehicle")
scenario_rows = Dataset("scenario_rows", "scenarios", Layout.ROWS, schema.SCENARIO,
                        "one row per finished scenario, written as each finishes")
scenarios = Dataset("scenarios", "scenarios.parquet", Layout.TABLE, schema.SCENARIO,
                    "every finished scenario, rebuilt from scenario_rows at the stage's end")
energy = Dataset("energy", "energy", Layout.PARTITIONED, schema.ENERGY,
                 "one row per vehicle per powertrain")
fleet = Dataset("fleet", "fleet.parquet", Layout.TABLE, schema.FLEET,
                "fleet totals per scenario and powertrain (pipeline.energy.aggregate)")
normalisation = Dataset("normalisation", "normalisation.parquet", Layout.TABLE,
                        schema.NORMALISATION, "the travel-time search result per grid cell")
normalisation_trials = Dataset("normalisation_trials", "normalisation", Layout.FOLDER, None,
                               "the travel-time search's trial runs (an output folder)")
manifest = Dataset("manifest", "manifest.json", Layout.JSON, None,
                   "resolved config, versions, fingerprints")
sumo_emissions = Dataset("sumo_emissions", "sumo_emissions.parquet", Layout.TABLE,
                         schema.SUMO_EMISSIONS,
                         "SUMO's emission models on the stored traces (the report's reference)")
report = Dataset("report", "report", Layout.FOLDER, None, "figures and tables")
plots = Dataset("plots", "plots", Layout.FOLDER, None, "per-scenario plots")
fcd = Dataset("fcd", "fcd", Layout.FOLDER, None,
              "SUMO FCD XML exports of stored trajectories (``pipeline export fcd``)")

DATASETS: dict[str, Dataset] = {d.name: d for d in (
    trajectories, vehicles, scenario_rows, scenarios, energy, fleet, normalisation,
    normalisation_trials, manifest, sumo_emissions, report, plots, fcd)}


#: Columns that mark this version's layout of a dataset; a file without one was written by an
#: older version and is refused by every reader (:meth:`Dataset.check_format`), naming the
#: command that rewrites it. Energy tables before issue 21.5 held the whole status text in
#: ``status``; fleet tables had no ``n_unchecked``.
LAYOUT_MARKERS = {"energy": ("status", "reason", "detail"),
                  "fleet": ("status", "reason", "n_unchecked")}

#: What recomputes a dataset in the current layout (for messages about old files).
RECOMPUTE = {
    "energy": "recompute it: `pipeline run energy --rerun-stale --out DIR` with the same workflow",
    "fleet": "recompute it: `pipeline run energy --rerun-stale --out DIR` with the same workflow",
    "trajectories": "recompute it: `pipeline run traffic --rerun-stale --out DIR` with the same "
                    "workflow",
    "scenarios": "recompute it: `pipeline run traffic --rerun-stale --out DIR` with the same "
                 "workflow",
}


#: The folders this program writes datasets into (relative to DIR): the only places where
#: cleanup looks for a killed run's temporaries.
DATASET_DIRS = tuple(d.relpath for d in DATASETS.values()
                     if d.layout in (Layout.PARTITIONED, Layout.ROWS, Layout.FOLDER))


def remove_stale_temporaries(out_dir: Path) -> int:
    """:func:`pipeline.store.remove_stale_temporaries` over this program's dataset folders."""
    return store.remove_stale_temporaries(out_dir, DATASET_DIRS)


def get(name: str) -> Dataset:
    try:
        return DATASETS[name]
    except KeyError:
        raise KeyError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}") from None


def trajectories_shared(wf) -> Fingerprint:
    """The settings every trajectory partition of a folder must share with workflow ``wf``
    (the traffic stage writes them; the energy stage checks its inputs against them)."""
    return Fingerprint(trajectories.name, config=config_keys(wf, "traffic"),
                       code=code_version("traffic"))


def read_scenarios(out_dir: Path) -> pd.DataFrame | None:
    """The scenario table: ``scenarios.parquet`` when it exists, else (while the traffic stage
    runs, or after it was interrupted) the per-scenario rows; one row per scenario id (the last
    written wins); ``None`` when neither exists.

    The one reader of the scenario table. The combined table wins over the per-scenario rows
    because it is what a finished stage wrote and what the fleet table and the report were
    computed from (the report and the fleet aggregation read it this way before; only the
    plots read the per-scenario row first)."""
    path = scenarios.path(out_dir)
    if path.exists():
        df = store.read_table(path, out_dir).to_pandas()
    else:
        parts = sorted(scenario_rows.path(out_dir).glob("*.parquet"))
        if not parts:
            return None
        df = pd.concat([store.read_table(p, out_dir).to_pandas() for p in parts],
                       ignore_index=True)
    return df.drop_duplicates("scenario_id", keep="last").reset_index(drop=True)


# ---- the manifest: the folder's record of every dataset's fingerprint and checksum ---------

def read_manifest(root: Path) -> dict:
    """The folder's manifest, {} if absent. A damaged one is moved to quarantine (the
    partitions carry their own fingerprints, from which it is rebuilt) and {} returned."""
    path = manifest.path(root)
    if not path.exists():
        return {}
    try:
        m = json.loads(path.read_text())
        _check_manifest_shape(m)
        return m
    except (ValueError, UnicodeDecodeError) as e:
        moved = store.quarantine(path, root)
        print(f"warning: {path}: not a valid manifest ({e}); moved to {moved}, rebuilt from "
              f"the partitions' fingerprints", file=sys.stderr)
        return {}


def _check_manifest_shape(m: Any) -> None:
    """``ValueError`` naming the first part of a manifest that has not our shape (valid JSON of
    another shape is as unusable as invalid JSON: moved aside and rebuilt)."""
    if not isinstance(m, dict):
        raise ValueError("not a JSON object")
    for key in ("partitions", "checksums", "stages", "config", "versions"):
        if key in m and not isinstance(m[key], dict):
            raise ValueError(f"'{key}' is not an object")
    for rel, fp in m.get("partitions", {}).items():
        if not isinstance(fp, dict):
            raise ValueError(f"partitions['{rel}'] is not an object")
    for rel, digest in m.get("checksums", {}).items():
        if not isinstance(digest, str):
            raise ValueError(f"checksums['{rel}'] is not a string")


def update_manifest(root: Path, partitions: dict[str, Fingerprint | None] | None = None,
                    checksums: dict[str, str] | None = None, **fields: Any) -> dict:
    """Read-modify-write ``manifest.json`` (atomically; the caller holds the folder lock).

    ``partitions`` maps a path under DIR (``trajectories/scenario_id=x``) to its fingerprint
    (None removes the entry, and its checksum). ``checksums`` maps a file's path under DIR to
    the SHA-256 of its bytes as written (:func:`pipeline.store.content_digest`), checked by
    :func:`check_content` before the file is used as an input."""
    m = read_manifest(root)
    m.update(fields)
    parts = m.setdefault("partitions", {})
    sums = m.setdefault("checksums", {})
    for rel, fp in (partitions or {}).items():
        if fp is None:
            parts.pop(rel, None)
            for k in [k for k in sums if k.startswith(rel + "/")]:
                del sums[k]
        else:
            parts[rel] = json.loads(fp.to_json())
    sums.update(checksums or {})
    # Pretty-printed, for people reading it. The indented encoder is pure Python (0.24 s per
    # write of a 1.6 MB manifest, one seed of the paper grid); the stages batch their entries
    # (pipeline.ledger), so the rewrites stay a small, linear cost.
    store.write_json_atomic(m, manifest.path(root), indent=1)
    return m


def check_content(root: Path, path: Path, recompute: str, recorded: dict | None = None) -> None:
    """``MissingPartitionError`` (exit STALE) if ``path`` differs from the bytes recorded in the
    manifest when it was written: edited in place (its fingerprint, kept in the footer by
    pyarrow, would still match). Files without a recorded digest (another tool's, a rebuilt
    manifest) are not checked. ``recompute`` says what to run."""
    m = read_manifest(root) if recorded is None else recorded
    rel = str(Path(path).relative_to(root))
    want = m.get("checksums", {}).get(rel)
    if want is not None and store.content_digest(path) != want:
        raise store.MissingPartitionError(
            f"{path}: changed after it was written (its content digest differs from "
            f"manifest.json's); {recompute} with --rerun-stale to recompute it, or choose a new "
            f"--out", ExitCode.STALE)
