"""Batched manifest updates: the cost of keeping ``manifest.json`` linear in the partitions.

``manifest.json`` is one JSON document; rewriting it after every partition made a stage's
bookkeeping quadratic in the grid (issue 23.3: 75 s of a 6.6 min energy stage for one seed of
the paper grid). A :class:`ManifestBatch` collects the entries of the partitions a stage writes
and rewrites the manifest only when the pending entries reach a quarter of those already
recorded (at least ``MIN_BATCH``), and once more when the stage ends, on every exit path but
SIGKILL. The entries written are then a geometric series: at most about five times the final
manifest's size over a whole stage, however large the grid.

Crash semantics (``tests/integration/test_bad_inputs.py::test_killed_manifest_batch_...``):

* a partition file is always complete before its entry exists (the file is renamed into place
  first, its entry is recorded later), so the manifest never names a file that was not
  written;
* a run killed between the two leaves finished files whose entries are missing. They are not
  lost: every partition carries its fingerprint in its footer, which is what the next run
  checks (the manifest mirrors it), and the next run's start records them again, digests
  included (``adopt``). The one thing such a file lacks until then is the content digest
  recorded at write time, so an edit made to it between the crash and the next start is not
  caught (it would be after).
"""

from __future__ import annotations

from pathlib import Path

from pipeline import catalog
from pipeline.provenance import Fingerprint

#: Fewest pending entries that trigger a rewrite (small grids: a handful of writes in all).
MIN_BATCH = 16
#: Rewrite when the pending entries reach this share of the recorded ones.
GROWTH = 0.25


class ManifestBatch:
    """Pending manifest entries of one stage under ``out_dir`` (the caller holds the lock)."""

    def __init__(self, out_dir: Path, recorded: int | None = None):
        self.out_dir = Path(out_dir)
        self.partitions: dict[str, Fingerprint | None] = {}
        self.checksums: dict[str, str] = {}
        if recorded is None:
            recorded = len(catalog.read_manifest(self.out_dir).get("partitions", {}))
        self.recorded = recorded
        self.writes = 0  # manifest rewrites made (benchmarks print it)

    def add(self, partitions: dict[str, Fingerprint | None],
            checksums: dict[str, str] | None = None) -> None:
        self.partitions.update(partitions)
        self.checksums.update(checksums or {})
        if len(self.partitions) >= max(MIN_BATCH, GROWTH * self.recorded):
            self.flush()

    def flush(self) -> None:
        if not (self.partitions or self.checksums):
            return
        m = catalog.update_manifest(self.out_dir, self.partitions, checksums=self.checksums)
        self.recorded = len(m.get("partitions", {}))
        self.partitions, self.checksums = {}, {}
        self.writes += 1

    def __enter__(self) -> "ManifestBatch":
        return self

    def __exit__(self, *exc) -> None:
        # Also after a failure or an interruption: what was written is recorded.
        self.flush()
