"""The dataset catalog: every dataset known by name, one scenario-table reader."""

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline import catalog, store
from pipeline.errors import CorruptPartitionError


def _row(sid: str, flow: float) -> pa.Table:
    return pa.table({"scenario_id": [sid], "flow_vph": [flow]})


def test_every_dataset_has_a_distinct_path():
    paths = [d.relpath for d in catalog.DATASETS.values()]
    assert len(set(paths)) == len(paths)
    assert catalog.get("energy") is catalog.energy
    with pytest.raises(KeyError, match="unknown dataset 'nope'"):
        catalog.get("nope")


def test_per_scenario_paths(tmp_path):
    assert catalog.trajectories.path(tmp_path, "a") == \
        tmp_path / "trajectories" / "scenario_id=a" / "part-0.parquet"
    assert catalog.scenario_rows.path(tmp_path, "a") == tmp_path / "scenarios" / "a.parquet"
    assert catalog.trajectories.manifest_key("a") == "trajectories/scenario_id=a"
    assert catalog.scenario_rows.manifest_key("a") == "scenarios/a.parquet"
    with pytest.raises(TypeError):
        catalog.fleet.path(tmp_path, "a")


def test_read_scenarios_prefers_the_combined_table(tmp_path):
    assert catalog.read_scenarios(tmp_path) is None
    rows = tmp_path / "scenarios"
    rows.mkdir()
    pq.write_table(_row("a", 1.0), rows / "a.parquet")
    pq.write_table(_row("b", 2.0), rows / "b.parquet")
    df = catalog.read_scenarios(tmp_path)  # no combined table yet: the rows
    assert list(df["scenario_id"]) == ["a", "b"] and list(df["flow_vph"]) == [1.0, 2.0]
    # the combined table wins (a finished stage wrote it), duplicates: the last one
    pq.write_table(pa.concat_tables([_row("a", 5.0), _row("a", 6.0)]), tmp_path / "scenarios.parquet")
    df = catalog.read_scenarios(tmp_path)
    assert list(df["scenario_id"]) == ["a"] and list(df["flow_vph"]) == [6.0]


def test_cleanup_covers_every_dataset_folder_of_the_catalog(tmp_path):
    """A killed run's temporaries are removed from every folder the catalog writes datasets
    into (the vehicles table was missing from store's own list before the names moved here),
    and nothing else is touched."""
    made = []
    for d in catalog.DATASETS.values():
        if d.layout is catalog.Layout.PARTITIONED:
            made.append(store.tmp_path(d.path(tmp_path, "x")))
        elif d.layout in (catalog.Layout.ROWS, catalog.Layout.FOLDER):
            made.append(store.tmp_path(d.path(tmp_path) / "x.parquet"))
    made.append(store.tmp_path(catalog.fleet.path(tmp_path)))
    for p in made:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"partial")
    user = tmp_path / "vehicles" / "notes.txt"
    user.write_text("mine")
    assert {"trajectories", "vehicles", "scenarios", "energy"} <= set(catalog.DATASET_DIRS)
    assert catalog.remove_stale_temporaries(tmp_path) == len(made)
    assert not any(p.exists() for p in made) and user.exists()


def test_a_damaged_scenario_row_is_quarantined_under_the_output_folder(tmp_path):
    rows = tmp_path / "scenarios"
    rows.mkdir()
    (rows / "a.parquet").write_bytes(b"PAR1 not parquet PAR1")
    with pytest.raises(CorruptPartitionError):
        catalog.read_scenarios(tmp_path)
    assert list((tmp_path / "quarantine" / "scenarios").glob("a.parquet.*"))
    assert not (rows / "quarantine").exists()


def test_the_manifest_is_read_and_written_through_the_catalog(tmp_path):
    assert catalog.read_manifest(tmp_path) == {}
    catalog.update_manifest(tmp_path, checksums={"fleet.parquet": "abc"}, config={"k": 1})
    assert catalog.manifest.path(tmp_path).exists()
    m = catalog.read_manifest(tmp_path)
    assert m["checksums"] == {"fleet.parquet": "abc"} and m["config"] == {"k": 1}
