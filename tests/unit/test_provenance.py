"""Fingerprints, checksummed partitions, quarantine, cleanup and the folder lock (no SUMO)."""

import multiprocessing
import os

import numpy as np
import pyarrow as pa
import pytest

from pipeline import catalog, store
from pipeline.workflow import load_workflow
from pipeline.errors import CorruptPartitionError, InputError, LockedError
from pipeline.provenance import Fingerprint, config_keys, describe_change


def test_stage_keys_follow_the_dependency_table():
    wf = load_workflow(None)
    traffic, energy = config_keys(wf, "traffic"), config_keys(wf, "energy")
    assert traffic["study.duration_s"] == 3600.0 and traffic["humans.cc2_m"] == 4.0
    assert not any(k.startswith(("energy.", "study.flows", "study.seeds")) for k in traffic)
    assert "road.cell_length_m" not in traffic  # plots only
    assert energy["road.boundary_m"] == 500.0 and energy["energy.powertrains"] == ["cv", "ev", "hev"]
    assert "energy.vehicles_per_task" not in energy  # task size changes no number
    assert not any(k.startswith(("humans.", "study.")) for k in energy)


def test_difference_is_named_with_both_values():
    a = Fingerprint("energy", config={"road.boundary_m": 500.0, "energy.powertrains": ["cv"]})
    b = Fingerprint("energy", config={"road.boundary_m": 100.0, "energy.powertrains": ["cv"]})
    assert a.digest != b.digest
    assert describe_change(a, b) == "road.boundary_m=500.0, this run has 100.0"
    c = Fingerprint.from_json(a.to_json())
    assert c == a and c.digest == a.digest


def test_nan_setting_equals_itself():
    a = Fingerprint("trajectories", scenario={"cav_max_speed_mps": float("nan")})
    b = Fingerprint.from_json(a.to_json())
    assert a == b and not a.differences(b)
    assert a != Fingerprint("trajectories", scenario={"cav_max_speed_mps": 20.0})


def test_fingerprint_and_checksums_survive_a_write(tmp_path):
    fp = Fingerprint("trajectories", config={"study.duration_s": 60.0})
    table = pa.table({"x": np.arange(50_000, dtype=float)})
    path = store.write_partition(tmp_path, "trajectories", "s1", table, fp)
    assert store.read_fingerprint(path) == fp
    b = bytearray(path.read_bytes())
    for i in range(len(b) // 3, len(b) // 3 + 32):
        b[i] ^= 0xFF
    path.write_bytes(bytes(b))
    with pytest.raises(CorruptPartitionError, match="checksum"):
        store.read_table(path)
    assert not path.exists()
    moved = list((tmp_path / "quarantine").rglob("part-0.parquet.*"))
    assert len(moved) == 1 and moved[0].read_bytes() == bytes(b)  # kept, byte for byte


def test_cleanup_matches_only_our_names(tmp_path):
    ours = tmp_path / "energy" / "scenario_id=a" / (".part-0.parquet." + "0f" * 16 + ".pipeline-tmp")
    ours.parent.mkdir(parents=True)
    ours.write_text("x")
    keep = [tmp_path / ".part-0.parquet.1234.tmp", tmp_path / "x.pipeline-tmp",
            tmp_path / "deep" / "a" / (".f." + "0f" * 16 + ".pipeline-tmp")]
    for p in keep:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("x")
    assert catalog.remove_stale_temporaries(tmp_path) == 1
    assert not ours.exists() and all(p.exists() for p in keep)


def _try_lock(path, q):
    try:
        with store.output_lock(path):
            q.put("got it")
    except LockedError as e:
        q.put(str(e))


def test_lock_is_exclusive_across_processes_and_reentrant_within_one(tmp_path):
    with store.output_lock(tmp_path):
        with store.output_lock(tmp_path):  # the study runner takes it around the stages
            pass
        q = multiprocessing.get_context("spawn").Queue()
        p = multiprocessing.get_context("spawn").Process(target=_try_lock, args=(tmp_path, q))
        p.start()
        p.join(60)
        assert q.get(timeout=5) == f"{tmp_path}: in use by another run (pid {os.getpid()}); " \
                                    f"wait for it to finish or choose another --out"
    p = multiprocessing.get_context("spawn").Process(target=_try_lock, args=(tmp_path, q))
    p.start()
    p.join(60)
    assert q.get(timeout=5) == "got it"


def test_output_folder_checks(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    assert store.resolve_out("~/runs/x") == tmp_path / "runs" / "x"
    assert (tmp_path / "runs" / "x").is_dir()
    with pytest.raises(InputError, match="empty output folder"):
        store.resolve_out("  ")
    (tmp_path / "f").write_text("mine")
    with pytest.raises(InputError, match="existing file, not a folder"):
        store.resolve_out(tmp_path / "f")
    with pytest.raises(InputError, match="no such output folder"):
        store.resolve_out(tmp_path / "new", create=False)
    assert not (tmp_path / "new").exists()
