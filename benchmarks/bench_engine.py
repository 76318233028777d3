"""The engine's own costs, inputs of the scaling model in docs/performance.md (issue 23.3/23.4).

Prints:

* **scheduler overhead per task**: ``--tasks`` trivial tasks (each returns its argument)
  submitted to a local cluster of ``--workers`` single-threaded workers and gathered, the
  cluster already running: wall time per task (the scheduler, the comms and the worker's
  bookkeeping, with nothing to compute);
* **transfer per task**: the same with a payload of ``--payload-mb`` returned by every task
  (what a traffic task sends back: its trajectory file's bytes), per task and in MB/s;
* **client write throughput**: the driver storing a worker's file (``transport.write_encoded``:
  footer check, atomic write, SHA-256 for the manifest) of ``--payload-mb``, MB/s;
* **manifest bookkeeping**: the time to record P partitions with real fingerprints, batched
  (``pipeline.ledger.ManifestBatch``, what the stages do) and, for the smaller P, one rewrite
  per partition (what they did before): the batched cost per partition stays flat as P grows
  (linear in total), the per-partition rewrite's grows with P (quadratic in total).

Usage: python benchmarks/bench_engine.py [--workers 2] [--tasks 2000] [--payload-mb 15]
       [--out /tmp/bench_engine]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline import catalog, cluster, store, transport
from pipeline.ledger import ManifestBatch
from pipeline.traffic.scenario import Scenario
from pipeline.traffic.stage import fingerprint, partition_entries
from pipeline.workflow import load_workflow


def _echo(x):
    return x


def _make(n_bytes: int, k: int) -> bytes:
    return k.to_bytes(8, "little") + bytes(n_bytes - 8)


def scheduler_overhead(workers: int, n_tasks: int, payload_mb: float) -> None:
    with cluster.client(None, workers) as c:
        c.gather(c.map(_echo, range(workers * 4)))  # warm: workers up, functions known
        t0 = time.perf_counter()
        c.gather(c.map(_echo, range(n_tasks), pure=False))
        dt = time.perf_counter() - t0
        print(f"scheduler overhead: {n_tasks} trivial tasks on {workers} workers in "
              f"{dt:.2f} s: {dt / n_tasks * 1e3:.2f} ms per task wall "
              f"({dt / n_tasks * workers * 1e3:.2f} ms per task per worker)")
        n_big = 20
        size = int(payload_mb * 1e6)
        t0 = time.perf_counter()
        got = c.gather(c.map(_make, [size] * n_big, range(n_big), pure=False))
        dt = time.perf_counter() - t0
        assert sum(len(g) for g in got) == n_big * size
        print(f"transfer to the driver: {n_big} tasks returning {payload_mb:g} MB each in "
              f"{dt:.2f} s: {dt / n_big:.3f} s per task, {n_big * size / 1e6 / dt:.0f} MB/s "
              f"(making the payload included)")


def write_throughput(out: Path, payload_mb: float) -> None:
    n = int(payload_mb * 1e6 / 8 / 4)
    rng = np.random.default_rng(1)
    table = pa.table({k: rng.standard_normal(n) for k in ("a", "b", "c", "d")})
    fp = store.Fingerprint("bench", config={"n": n})
    data = transport.encode_parquet(table, fp)
    k = 10
    t0 = time.perf_counter()
    for i in range(k):
        transport.write_encoded(data, out / "writes" / f"f{i}.parquet", fp)
    dt = time.perf_counter() - t0
    print(f"client write throughput: {k} files of {len(data) / 1e6:.1f} MB in {dt:.2f} s: "
          f"{k * len(data) / 1e6 / dt:.0f} MB/s (footer check, atomic write, SHA-256)")


def manifest_cost(out: Path) -> None:
    wf = load_workflow(None)
    for n, per_partition in ((100, True), (400, True), (400, False), (1600, False),
                             (6400, False)):
        d = out / f"manifest-{n}-{per_partition}"
        d.mkdir(parents=True)
        entries = [partition_entries(f"s{k}", fingerprint(
            wf, Scenario(1000.0 + k, 0.5, k, "mpc", wf.cav.max_speed_mps))) for k in range(n)]
        sums = [{f"trajectories/scenario_id=s{k}/part-0.parquet": "sha256:" + "0" * 32}
                for k in range(n)]
        t0 = time.perf_counter()
        if per_partition:
            for e, s in zip(entries, sums):
                catalog.update_manifest(d, e, checksums=s)
            writes = n
        else:
            with ManifestBatch(d, 0) as batch:
                for e, s in zip(entries, sums):
                    batch.add(e, s)
            writes = batch.writes
        dt = time.perf_counter() - t0
        how = "one rewrite per partition" if per_partition else "batched (pipeline.ledger)"
        size = catalog.manifest.path(d).stat().st_size
        print(f"manifest, {n:5d} scenarios ({2 * n} entries), {how:26s}: {dt:7.2f} s, "
              f"{dt / n * 1e3:6.2f} ms per scenario, {writes} rewrites, final "
              f"{size / 1e6:.1f} MB")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tasks", type=int, default=2000)
    ap.add_argument("--payload-mb", type=float, default=15.0)
    ap.add_argument("--out", default="/tmp/bench_engine")
    a = ap.parse_args()
    out = Path(a.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    print("(measured on a shared machine: compare ratios within one run)")
    scheduler_overhead(a.workers, a.tasks, a.payload_mb)
    write_throughput(out, a.payload_mb)
    manifest_cost(out)
    shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
