"""A study on a real dask cluster whose workers cannot see the output folder (issue 23.2) nor
the FMUs, and what its workers leave behind (issue 24.8).

A real ``dask scheduler`` and two ``dask worker`` processes, each worker started in a mount
namespace of its own (``unshare -m``) with a tmpfs mounted over the folder that holds the run's
output and over ``fmus/``: whatever a worker writes there lands in its private tmpfs and is
gone, and whatever it reads there does not exist. Needs root (mount namespaces).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
SMOKE = str(REPO / "workflows" / "smoke.toml")
# The smoke study on a shorter window (the cheapest one every stage accepts; 2 scenarios).
WINDOW = ["--set", "study.duration_s=150"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask() -> str:
    return str(Path(sys.executable).with_name("dask"))


def _can_unshare() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs none /mnt"],
                       capture_output=True)
    return r.returncode == 0


class Cluster:
    def __init__(self, root: Path, hidden: list[Path]):
        self.root, self.hidden = root, hidden
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.scratch = root / "worker-scratch"  # the workers' own disk (visible to the test)
        self.scratch.mkdir()
        self.procs: dict[str, subprocess.Popen] = {}
        self.start("scheduler", [_dask(), "scheduler", "--host", "127.0.0.1", "--port",
                                 str(self.port), "--no-dashboard"])

    def start(self, name: str, argv: list[str]) -> None:
        log = open(self.root / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen(argv, cwd=str(REPO), stdout=log,
                                            stderr=subprocess.STDOUT, start_new_session=True)

    def start_worker(self, name: str) -> None:
        mounts = " && ".join(f"mount -t tmpfs none {h}" for h in self.hidden)
        worker = (f"exec {_dask()} worker {self.address} --nthreads 1 --no-nanny "
                  f"--no-dashboard --name {name} --local-directory {self.scratch}")
        self.start(name, ["unshare", "-m", "sh", "-c", f"{mounts} && {worker}"])

    def wait_for(self, n: int) -> None:
        from distributed import Client

        with Client(self.address, timeout=30) as c:
            c.wait_for_workers(n, timeout=60)

    def stop(self, name: str, sig=signal.SIGTERM) -> None:
        p = self.procs.pop(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def close(self) -> None:
        for name in [n for n in self.procs if n != "scheduler"] + ["scheduler"]:
            if name in self.procs:
                self.stop(name)


@pytest.fixture(scope="module")
def blind(tmp_path_factory):
    if not _can_unshare():
        pytest.skip("needs root and unshare -m (mount namespaces)")
    root = tmp_path_factory.mktemp("blind")
    hidden = root / "hidden"  # the output folders live here
    hidden.mkdir()
    c = Cluster(root, [hidden, REPO / "fmus"])
    try:
        for name in ("w0", "w1"):
            c.start_worker(name)
        c.wait_for(2)
        yield c, hidden
    finally:
        c.close()


def _run(args: list[str], timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def _digests(out: Path, dataset: str) -> dict[str, str]:
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((out / dataset).rglob("*.parquet"))}


def test_study_without_a_shared_disk_equals_a_local_run(blind):
    c, hidden = blind
    # The workers really are blind: a file the driver makes there does not exist for them.
    (hidden / "probe.txt").write_text("driver only")
    from distributed import Client

    with Client(c.address, timeout=30) as client:
        seen = client.run(os.path.exists, str(hidden / "probe.txt"))
        fmu_seen = client.run(os.path.exists, str(REPO / "fmus" / "cv.fmu"))
    assert set(seen.values()) == {False} and set(fmu_seen.values()) == {False}, (seen, fmu_seen)
    assert (REPO / "fmus" / "cv.fmu").exists()

    remote, local = hidden / "remote", hidden / "local"
    r = _run(["run", "study", "-w", SMOKE, *WINDOW, "--scheduler", c.address, "--out",
              str(remote), "-q"])
    assert r.returncode in (0, 6), r.stderr  # 6: some row failed (the same locally, below)
    l_ = _run(["run", "study", "-w", SMOKE, *WINDOW, "--workers", "2", "--out", str(local),
               "-q"])
    assert l_.returncode == r.returncode, l_.stderr
    # Byte-identical partitions: the workers send the files' bytes, the driver writes them.
    for dataset in ("trajectories", "energy"):
        a, b = _digests(remote, dataset), _digests(local, dataset)
        assert a and a == b, dataset
    assert hashlib.sha256((remote / "fleet.parquet").read_bytes()).digest() == \
        hashlib.sha256((local / "fleet.parquet").read_bytes()).digest()
    timing = ["wall_time_s"]  # how long it took: the one column that may differ
    sa = pd.read_parquet(remote / "scenarios.parquet").drop(columns=timing)
    sb = pd.read_parquet(local / "scenarios.parquet").drop(columns=timing)
    pd.testing.assert_frame_equal(sa, sb)
    assert (remote / "report" / "index.html").exists()
    # Resume works there too: everything is found done, nothing rewritten.
    before = {p: p.stat().st_mtime_ns for d in ("trajectories", "scenarios", "energy")
              for p in (remote / d).rglob("*.parquet")}
    again = _run(["run", "traffic", "-w", SMOKE, *WINDOW, "--scheduler", c.address,
                  "--out", str(remote)])
    assert again.returncode == 0 and "2 already done, 0 to run" in again.stderr, again.stderr
    assert {p: p.stat().st_mtime_ns for p in before} == before
    # No scenario's scratch folder is left on the workers (the FMU copies and extractions
    # stay for the worker's life: its instances are cached).
    assert not list(c.scratch.rglob("scenario-*"))


def test_workers_leave_nothing_behind(blind):
    """Issue 24.8 on external workers: everything our tasks put on a worker's disk lies in its
    dask directory, removed when the worker stops; a killed worker's is removed when the next
    worker starts there."""
    c, hidden = blind
    ours = lambda: sorted(p.name for p in c.scratch.rglob("*")  # noqa: E731
                          if p.name.startswith(("fmu_", "gfmu_", "scenario-", "pipeline")))
    out = hidden / "energy-only"
    r = _run(["run", "traffic", "-w", SMOKE, *WINDOW, "--set", "study.penetrations=[0.0]",
              "--workers", "1", "--out", str(out), "-q"])
    assert r.returncode == 0, r.stderr
    r = _run(["run", "energy", "-w", SMOKE, *WINDOW, "--set", "study.penetrations=[0.0]",
              "--scheduler", c.address, "--out", str(out), "-q"])
    assert r.returncode in (0, 6), r.stderr
    assert any(n.startswith("fmu_") for n in ours()), ours()  # the workers did extract FMUs
    c.stop("w0", signal.SIGTERM)
    c.stop("w1", signal.SIGKILL)
    assert ours(), "a killed worker leaves its directory (removed by the next start)"
    c.start_worker("w2")
    c.wait_for(1)
    deadline = time.time() + 20
    while ours() and time.time() < deadline:
        time.sleep(0.2)
    assert ours() == []


def test_a_declared_controller_file_travels_to_blind_workers(blind):
    """A ``[controllers.<name>]`` class in a ``.py`` file next to the workflow, which the
    workers cannot see: the file goes with the task, and the run equals a local one."""
    from tests.integration.test_controller_plugin import _workflow

    c, hidden = blind
    (hidden / "own-controller").mkdir()
    # The shortest road and window the traffic stage accepts: the equality is the point.
    wf = _workflow(hidden / "own-controller", duration_s=20, extra="[road]\nlength_m = 1200\n")
    remote, local = hidden / "own-controller" / "remote", hidden / "own-controller" / "local"
    r = _run(["run", "traffic", "-w", str(wf), "--scheduler", c.address, "--out", str(remote),
              "-q"])
    assert r.returncode == 0, r.stderr
    l_ = _run(["run", "traffic", "-w", str(wf), "--workers", "1", "--out", str(local), "-q"])
    assert l_.returncode == 0, l_.stderr
    a, b = _digests(remote, "trajectories"), _digests(local, "trajectories")
    assert a and a == b
    driven = pd.read_parquet(remote / "trajectories", columns=["controller"])["controller"]
    assert (driven == "gap").any()  # the shipped class did drive CAVs
