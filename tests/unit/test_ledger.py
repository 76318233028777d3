"""Batched manifest updates (issue 23.3): few rewrites, nothing lost on an exception."""

from __future__ import annotations

import math

import pytest

from pipeline import catalog, ledger
from pipeline.provenance import Fingerprint


def _fp(k: int) -> Fingerprint:
    return Fingerprint("trajectories", scenario={"k": k})


def test_rewrites_grow_logarithmically_and_everything_is_recorded(tmp_path, monkeypatch):
    calls = []
    real = catalog.update_manifest
    monkeypatch.setattr(catalog, "update_manifest",
                        lambda *a, **k: calls.append(len(a[1] or {})) or real(*a, **k))
    n = 2000
    with ledger.ManifestBatch(tmp_path, 0) as batch:
        for k in range(n):
            batch.add({f"trajectories/scenario_id=s{k}": _fp(k)},
                      {f"trajectories/scenario_id=s{k}/part-0.parquet": f"sha256:{k:032d}"})
            if k < ledger.MIN_BATCH - 1:
                assert not calls  # nothing written before a batch is full
    # Each rewrite adds at least a quarter of what is recorded: the count of rewrites is
    # logarithmic in n (bound computed from the growth rule), their total size linear.
    bound = 16 + math.log(n / 16) / math.log(1.25) + 2  # MIN_BATCH 16, a quarter: the docs
    assert len(calls) <= bound, calls
    assert sum(calls) == n
    m = catalog.read_manifest(tmp_path)
    assert len(m["partitions"]) == n and len(m["checksums"]) == n


def test_pending_entries_are_written_when_the_stage_fails(tmp_path):
    with pytest.raises(RuntimeError):
        with ledger.ManifestBatch(tmp_path, 0) as batch:
            batch.add({"energy/scenario_id=a": _fp(1)})
            raise RuntimeError("a task failed")
    assert list(catalog.read_manifest(tmp_path)["partitions"]) == ["energy/scenario_id=a"]
    text = catalog.manifest.path(tmp_path).read_text()
    assert "\n " in text  # pretty-printed, for people reading it
