"""The energy stage on 1 and 2 workers over an existing study's trajectories (issue 23:
"energy 1 -> 2 workers >= 1.8x on the default study"), the cluster started before the clock.

For each worker count the trajectories (hard links) and scenario tables of ``SRC`` are put in
a fresh folder and the energy stage runs there; printed: wall time, and the driver's own CPU
time (this process and its threads; the workers are other processes), whose share of the
wall time bounds what more workers can give.

Usage: python benchmarks/bench_energy_scaling.py SRC [--workflow workflows/default.toml]
       [--workers 1,2] [--repeats 3] [--out /tmp/bench_energy_scaling]
(``SRC``: a folder made by ``pipeline run traffic`` or ``./dev study``, with the same workflow.)
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import time
from pathlib import Path

from pipeline import catalog, cluster
from pipeline.energy.stage import run_energy
from pipeline.workflow import load_workflow

ROOT = Path(__file__).resolve().parents[1]


def _one(src: Path, out: Path, wf, n: int) -> tuple[float, float]:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    for d in (catalog.trajectories, catalog.scenario_rows):
        shutil.copytree(d.path(src), d.path(out), copy_function=os.link)
    for d in (catalog.manifest, catalog.scenarios):
        shutil.copy(d.path(src), d.path(out))
    with cluster.session(None, n):
        with cluster.client(None, n) as c:
            c.wait_for_workers(n)
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        run_energy(wf, out, workers=n, progress=False)
        t1, r1 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    return t1 - t0, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("--workflow", type=Path, default=ROOT / "workflows" / "default.toml")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_energy_scaling"))
    a = ap.parse_args()
    wf = load_workflow(a.workflow)
    counts = [int(x) for x in a.workers.split(",")]
    walls: dict[int, list[float]] = {n: [] for n in counts}
    for r in range(a.repeats):  # alternating, so drift hits every count alike
        for n in counts:
            wall, cpu = _one(a.src, a.out / f"w{n}", wf, n)
            walls[n].append(wall)
            print(f"run {r + 1} workers={n}: wall {wall:.2f} s, driver CPU {cpu:.2f} s "
                  f"({100 * cpu / wall:.0f} % of wall)", flush=True)
    base = statistics.median(walls[counts[0]])
    for n in counts[1:]:
        print(f"{counts[0]} -> {n} workers: {base / statistics.median(walls[n]):.2f}x "
              f"(medians of {a.repeats}; issue 23 target for 1 -> 2: >= 1.8x)")


if __name__ == "__main__":
    main()
