"""``--out s3://bucket/prefix`` against a real S3 HTTP API (moto's server; issue 23.2).

The smoke workflow's all-human scenario (150 s, the shortest window every stage accepts) is
run to S3 and to a local folder; the remote objects must equal the local files byte for byte
(trajectories, energy, fleet) and carry the same fingerprints and checksums. Then: a resume
from another machine (a new mirror) finds everything done and uploads nothing, a changed
setting is refused as stale and ``--rerun-stale`` replaces it, a damaged object is caught by its checksum and moved to
``quarantine/`` on the remote, and the errors of an unreachable or missing bucket.

Everything is read back through S3 (s3fs), never from the run's mirror.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline import remote, store
from pipeline.cli import main
from pipeline.errors import ExitCode

pytestmark = pytest.mark.integration
s3fs = pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

ROOT = Path(__file__).resolve().parents[2]
SMOKE = str(ROOT / "workflows" / "smoke.toml")
SID = "f1500_p000_s1_human"
BASE = ["-w", SMOKE, "--set", "study.penetrations=[0.0]", "--set", "study.duration_s=150",
        "--workers", "2", "-q"]
URL = "s3://results/study-a"


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server on a free port, the environment pointing at it, one bucket."""
    srv = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    srv.start()
    host, port = srv.get_host_and_port()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": f"http://{host}:{port}"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.mkdir("results")
    try:
        yield fs
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        srv.stop()


@pytest.fixture(autouse=True)
def mirrors(tmp_path, monkeypatch):
    monkeypatch.setattr(remote, "MIRROR_ROOT", tmp_path / "mirrors")
    return tmp_path / "mirrors"


def _run(argv, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = main(argv)
    return int(code), capsys.readouterr().err


def _objects(fs, url: str = URL) -> dict[str, str]:
    """{key under the prefix: ETag} of every remote object."""
    fs.invalidate_cache()
    prefix = url.removeprefix("s3://") + "/"
    # A prefix with no object yet is answered by s3fs with an info lookup: if a writer's first
    # object lands between the two requests, that lookup is a directory entry (no ETag).
    return {k[len(prefix):]: v["ETag"] for k, v in fs.find(prefix, detail=True).items()
            if v.get("type") == "file"}


def _remote_digests(fs, dataset: str) -> dict[str, str]:
    prefix = URL.removeprefix("s3://") + "/"
    return {k[len(prefix):]: hashlib.sha256(fs.cat_file(k)).hexdigest()
            for k in sorted(fs.find(prefix + dataset)) if k.endswith(".parquet")}


def _local_digests(out: Path, dataset: str) -> dict[str, str]:
    return {p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((out / dataset).rglob("*.parquet"))}


@pytest.fixture(scope="module")
def runs(s3, tmp_path_factory):
    """Traffic then energy to S3, each from a fresh mirror (two machines), and locally."""
    base = tmp_path_factory.mktemp("remote-out")
    local = base / "local"
    saved = remote.MIRROR_ROOT
    try:
        for i, stage in enumerate(("traffic", "energy")):
            remote.MIRROR_ROOT = base / f"machine-{i}"
            assert main(["run", stage, *BASE, "--out", URL]) == ExitCode.OK, stage
            assert main(["run", stage, *BASE, "--out", str(local)]) == ExitCode.OK, stage
    finally:
        remote.MIRROR_ROOT = saved
    return local


def test_s3_datasets_equal_a_local_run(s3, runs):
    local = runs
    for dataset in ("trajectories", "energy", "scenarios"):
        a, b = _remote_digests(s3, dataset), _local_digests(local, dataset)
        if dataset == "scenarios":  # wall_time_s differs from run to run: compare the rest
            assert set(a) == set(b) and a
            continue
        assert a and a == b, dataset
    fleet = s3.cat_file("results/study-a/fleet.parquet")
    assert hashlib.sha256(fleet).digest() == \
        hashlib.sha256((local / "fleet.parquet").read_bytes()).digest()
    timing = ["wall_time_s"]
    sa = pd.read_parquet(io.BytesIO(s3.cat_file("results/study-a/scenarios.parquet")))
    pd.testing.assert_frame_equal(sa.drop(columns=timing),
                                  pd.read_parquet(local / "scenarios.parquet").drop(columns=timing))
    # the manifests record the same fingerprints and content digests
    m_remote = json.loads(s3.cat_file("results/study-a/manifest.json"))
    m_local = store.read_json(local / "manifest.json")
    assert m_remote["partitions"] == m_local["partitions"]
    assert {k: v for k, v in m_remote["checksums"].items() if not k.startswith("scenarios/")} \
        == {k: v for k, v in m_local["checksums"].items() if not k.startswith("scenarios/")}
    # every digest the manifest records is that of the object stored under its key
    copy = local.parent / "object.bin"
    for rel, digest in m_remote["checksums"].items():
        copy.write_bytes(s3.cat_file(f"results/study-a/{rel}"))
        assert store.content_digest(copy) == digest, rel
    assert ".lock" not in _objects(s3)  # released
    assert not [k for k in _objects(s3) if k.endswith(".pipeline-tmp")]


def test_resume_from_another_machine_recomputes_and_uploads_nothing(s3, runs, capsys,
                                                                   monkeypatch):
    before = _objects(s3)
    uploaded = []
    put = remote.Mirror._put
    monkeypatch.setattr(remote.Mirror, "_put", lambda self, rel, copy_of=None: (
        uploaded.append(rel), put(self, rel, copy_of)))
    code, err = _run(["run", "traffic", *BASE[:-1], "--out", URL], capsys)  # a new mirror
    assert code == ExitCode.OK and "1 already done, 0 to run" in err, err
    assert URL in err and "mirrors" not in err, err  # progress names the URL
    code, err = _run(["run", "energy", *BASE[:-1], "--out", URL], capsys)
    assert code == ExitCode.OK and "1 scenario(s) already done, skipped" in err, err
    after = _objects(s3)
    # the same objects, none duplicated; the stored datasets not even uploaded again (what a
    # finished stage rewrites locally too is: the manifest, the tables rebuilt at stage end)
    assert set(after) == set(before)
    assert not [r for r in uploaded if r.startswith(("trajectories/", "energy/", "scenarios/"))]
    assert set(uploaded) <= {"manifest.json", "scenarios.parquet", "fleet.parquet"}, uploaded


def test_killed_run_resumes_from_what_reached_the_remote(s3, runs, tmp_path, capsys,
                                                         monkeypatch):
    """SIGKILL the CLI (whole session, as a crash) once its first scenario is on S3; rerun
    on the same machine: the dead run's lock object is taken over, the stored scenario is
    neither recomputed nor uploaded again, the other one is run, nothing is duplicated."""
    url = "s3://results/killed"
    argv = ["run", "traffic", *BASE[:-3], "--set", "study.flows_vph=[1500,1300]",
            "--workers", "1", "-q", "--out", url]
    env = {**os.environ, "PIPELINE_MIRROR_DIR": str(tmp_path / "mirrors")}
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *argv], cwd=ROOT, env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not [k for k in _objects(s3, url) if k.startswith("scenarios/")]:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    at_kill = _objects(s3, url)
    done = [k for k in at_kill if k.startswith("trajectories/")]
    assert len(done) == 1 and ".lock" in at_kill, ("kill came too late to test resume", at_kill)
    uploaded = []
    put = remote.Mirror._put
    monkeypatch.setattr(remote.Mirror, "_put", lambda self, rel, copy_of=None: (
        uploaded.append(rel), put(self, rel, copy_of)))
    code, err = _run(argv[:-3] + ["--out", url], capsys)
    assert code == ExitCode.OK, err
    assert "taking over the lock of a dead run" in err and "1 already done, 1 to run" in err, err
    assert done[0] not in uploaded and f"scenarios/{done[0].split('=')[1].split('/')[0]}.parquet" \
        not in uploaded, uploaded
    final = _objects(s3, url)
    assert final[done[0]] == at_kill[done[0]] and ".lock" not in final
    trajectories = sorted(k for k in final if k.startswith("trajectories/"))
    assert trajectories == [f"trajectories/scenario_id=f{f}_p000_s1_human/part-0.parquet"
                            for f in (1300, 1500)]
    m = json.loads(s3.cat_file("results/killed/manifest.json"))
    copy = tmp_path / "object.parquet"
    for rel in trajectories:
        copy.write_bytes(s3.cat_file(f"results/killed/{rel}"))
        fp = store.read_fingerprint(copy)
        assert m["partitions"][rel.rsplit("/", 1)[0]]["digest"] == fp.digest
        assert m["checksums"][rel] == store.content_digest(copy)
    # the scenario the local run made too: the same bytes
    assert (runs / f"trajectories/scenario_id={SID}/part-0.parquet").read_bytes() == \
        s3.cat_file(f"results/killed/trajectories/scenario_id={SID}/part-0.parquet")


def test_export_reads_and_writes_the_remote(s3, runs, capsys):
    capsys.readouterr()
    code = main(["export", "fcd", "--out", URL, "--scenario", SID])
    out = capsys.readouterr().out.strip()
    assert code == ExitCode.OK and out == f"{URL}/fcd/{SID}.fcd.xml", out
    xml = s3.cat_file(f"results/study-a/fcd/{SID}.fcd.xml")
    assert xml.startswith(b"<?xml") and xml.count(b"<timestep ") > 100
    assert ".lock" not in _objects(s3)


def test_changed_setting_is_stale_then_rerun_stale_replaces_it(s3, runs, capsys):
    before = _objects(s3)
    argv = ["run", "traffic", *BASE, "--set", "road.step_s=0.2", "--out", URL]
    code, err = _run(argv, capsys)
    assert code == ExitCode.STALE and URL in err and "--rerun-stale" in err, err
    assert _objects(s3) == before  # nothing written, remotely included
    code, err = _run([*argv, "--rerun-stale"], capsys)
    assert code == ExitCode.OK, err
    after = _objects(s3)
    rel = f"trajectories/scenario_id={SID}/part-0.parquet"
    assert set(after) == set(before) and after[rel] != before[rel]  # replaced, not added
    tmp = Path(runs).parent / "rerun.parquet"
    tmp.write_bytes(s3.cat_file(f"results/study-a/{rel}"))
    fp = store.read_fingerprint(tmp)
    assert fp.config["road.step_s"] == 0.2
    m = json.loads(s3.cat_file("results/study-a/manifest.json"))
    assert m["partitions"][f"trajectories/scenario_id={SID}"]["digest"] == fp.digest
    assert m["checksums"][rel] == store.content_digest(tmp)


def test_damaged_object_is_caught_and_quarantined_on_the_remote(s3, runs, capsys):
    from tests.integration.test_bad_inputs import _flip_middle

    key = f"results/study-a/trajectories/scenario_id={SID}/part-0.parquet"
    tmp = Path(runs).parent / "damaged.parquet"
    tmp.write_bytes(s3.cat_file(key))
    _flip_middle(tmp)
    with pytest.raises(Exception):
        pq.read_table(tmp, page_checksum_verification=True)  # really damaged
    s3.put_file(str(tmp), key)  # another writer's bad PUT
    code, err = _run(["run", "energy", *BASE, "--out", URL], capsys)
    assert code == ExitCode.CORRUPT, err
    assert f"{URL}/trajectories/scenario_id={SID}/part-0.parquet" in err and "quarantine" in err
    assert "mirrors" not in err, err
    objs = _objects(s3)
    assert f"trajectories/scenario_id={SID}/part-0.parquet" not in objs
    (moved,) = [k for k in objs if k.startswith(f"quarantine/trajectories/scenario_id={SID}/")]
    assert hashlib.sha256(s3.cat_file(f"results/study-a/{moved}")).digest() == \
        hashlib.sha256(tmp.read_bytes()).digest()  # the damaged bytes, kept for inspection


def test_links_and_quarantine_are_server_side_copies_on_s3(s3, tmp_path):
    """An accepted normalisation trial (a hard link locally) and a quarantined file become
    server-side copies on S3 (CopyObject: no bytes uploaded again); the moved one is deleted."""
    import pyarrow as pa

    from pipeline import catalog

    url = "s3://results/links"
    with remote.mirrored(url) as out:
        src = catalog.trajectories.partition_path(out, "trial")
        catalog.trajectories.write_partition(out, "trial", pa.table({"time_s": [0.0, 0.1]}))
        calls = []
        put = remote.Mirror._put
        remote.Mirror._put = lambda self, rel, copy_of=None: (calls.append((rel, copy_of)),
                                                              put(self, rel, copy_of))
        try:
            store.link_or_copy(src, catalog.trajectories.partition_path(out, "grid"))
            moved = store.quarantine(src, out)
        finally:
            remote.Mirror._put = put
        trial = "trajectories/scenario_id=trial/part-0.parquet"
        assert calls == [("trajectories/scenario_id=grid/part-0.parquet", trial),
                         (moved.relative_to(out).as_posix(), trial)]  # copies of the object
    objs = _objects(s3, url)
    grid = s3.cat_file("results/links/trajectories/scenario_id=grid/part-0.parquet")
    assert grid == catalog.trajectories.partition_path(out, "grid").read_bytes()
    assert "trajectories/scenario_id=trial/part-0.parquet" not in objs
    assert s3.cat_file(f"results/links/{moved.relative_to(out).as_posix()}") == grid


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_missing_bucket_and_unreachable_endpoint_fail_before_anything(s3, capsys, monkeypatch):
    code, err = _run(["run", "traffic", *BASE, "--out", "s3://no-such-bucket/x"], capsys)
    assert code == ExitCode.INPUT and err.count("\n") == 1, err
    assert "s3://no-such-bucket/x" in err and "bucket does not exist" in err, err
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{_closed_port()}")
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    s3fs.S3FileSystem.clear_instance_cache()  # fsspec keeps one instance per set of options
    code, err = _run(["run", "traffic", *BASE, "--out", "s3://results/elsewhere"], capsys)
    assert code == ExitCode.INPUT and err.count("\n") == 1, err
    assert "s3://results/elsewhere: cannot list the output location" in err, err
