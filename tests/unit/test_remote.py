"""A remote ``--out`` (pipeline/remote.py) through ``file://`` URLs: the mirror's synchronisation,
the lock object and the errors, without SUMO (the S3 run is tests/integration/test_remote_out.py).

Every expectation is read back from the remote folder itself (plain file reads), never from the
mirror's own bookkeeping."""

from __future__ import annotations

import hashlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pytest

from pipeline import catalog, remote, remote_lock, store
from pipeline.cli import main
from pipeline.errors import ExitCode, InputError, LockedError
from pipeline.provenance import Fingerprint

SMOKE = str(Path(__file__).resolve().parents[2] / "workflows" / "smoke.toml")


@pytest.fixture(autouse=True)
def mirrors(tmp_path, monkeypatch):
    monkeypatch.setattr(remote, "MIRROR_ROOT", tmp_path / "mirrors")
    return tmp_path / "mirrors"


def _files(root: Path) -> dict[str, str]:
    """{path: sha256} of every file under a folder (what a remote holds), lock files aside."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


def _table(n: int) -> pa.Table:
    return pa.table({"time_s": [0.1 * i for i in range(n)], "vehicle_id": ["v"] * n})


def _fp(sid: str) -> Fingerprint:
    return Fingerprint("trajectories", config={"k": 1}, scenario={"id": sid})


def _write(out: Path, sid: str, n: int = 5) -> None:
    """A partition and its manifest entry, as a stage writes them."""
    catalog.trajectories.write_partition(out, sid, _table(n), _fp(sid))
    catalog.update_manifest(out, {f"trajectories/scenario_id={sid}": _fp(sid)},
                            checksums=store.partition_checksum(out, "trajectories", sid))


def test_every_write_reaches_the_remote_as_written(tmp_path):
    rem = tmp_path / "remote"
    with remote.mirrored(f"file://{rem}") as out:
        assert out != rem and out.is_dir()
        _write(out, "a")
        # uploaded at once (not at the end): a killed run loses at most the file in flight
        assert _files(rem) == _files(out)
        # the folder's own flock, as a plain-path run takes it
        assert (rem / ".lock").read_text().split()[0] == str(os.getpid())
        _write(out, "b")
        with store.output_lock(store.resolve_out(out / "normalisation")):  # as the study
            catalog.trajectories.write_partition(out / "normalisation", "t1", _table(2))
        mirror = _files(out)
    assert _files(rem) == mirror  # byte for byte
    assert set(mirror) == {"manifest.json", "trajectories/scenario_id=a/part-0.parquet",
                           "trajectories/scenario_id=b/part-0.parquet",
                           "normalisation/trajectories/scenario_id=t1/part-0.parquet"}
    # a nested output folder's lock (the normalisation trials') stays in the mirror too
    assert (out / "normalisation" / ".lock").exists()
    assert not (rem / "normalisation" / ".lock").exists()
    # no temporary left on the remote (uploads to a file system go through a rename)
    assert not [p for p in rem.rglob("*") if p.name.endswith(".pipeline-tmp")]


def test_files_written_outside_the_store_are_uploaded_at_the_end_manifest_last(tmp_path,
                                                                                 monkeypatch):
    rem = tmp_path / "remote"
    order = []
    put = remote.Mirror._put
    monkeypatch.setattr(remote.Mirror, "_put",
                        lambda self, rel, copy_of=None: (order.append(rel), put(self, rel, copy_of)))
    with remote.mirrored(f"file://{rem}") as out:
        _write(out, "a")
        order.clear()
        (out / "report").mkdir()
        (out / "report" / "index.md").write_text("# report\n")  # matplotlib, write_text...
        (out / "manifest.json").write_text(json.dumps({"partitions": {}}))
        (out / "zz.txt").write_text("sorted after the manifest by name")
    assert order == ["report/index.md", "zz.txt", "manifest.json"]
    assert (rem / "report" / "index.md").read_text() == "# report\n"


def test_the_mirror_follows_changes_made_on_the_remote(tmp_path):
    rem = tmp_path / "remote"
    url = f"file://{rem}"
    with remote.mirrored(url) as out:
        _write(out, "a")
        _write(out, "b")
    # another machine's run: one partition rewritten, one deleted, one added
    (rem / "trajectories" / "scenario_id=a" / "part-0.parquet").write_bytes(b"other bytes")
    (rem / "trajectories" / "scenario_id=b" / "part-0.parquet").unlink()
    (rem / "notes.txt").write_text("a user's file")
    with remote.mirrored(url) as out:
        got = _files(out)
    assert got == _files(rem)
    assert (out / "trajectories" / "scenario_id=a" / "part-0.parquet").read_bytes() == b"other bytes"


def test_a_new_mirror_of_an_existing_remote_downloads_it(tmp_path, mirrors):
    rem = tmp_path / "remote"
    with remote.mirrored(f"file://{rem}") as out:
        _write(out, "a")
    import shutil

    shutil.rmtree(mirrors)  # another machine, or a cleared cache
    with remote.mirrored(f"file://{rem}") as out:
        assert catalog.trajectories.list_partitions(out) == ["a"]
        assert catalog.read_manifest(out)["checksums"]
        got = _files(out)
    assert got == _files(rem)


def test_work_left_in_the_mirror_is_uploaded_when_the_remote_did_not_change(tmp_path):
    """A run that ended before its upload (network down, killed): the next run uploads it,
    because nobody wrote to the remote since."""
    rem = tmp_path / "remote"
    url = f"file://{rem}"
    with remote.mirrored(url) as out:
        _write(out, "a")
    # written in the mirror without a session: not uploaded
    catalog.trajectories.write_partition(out, "c", _table(3), _fp("c"))
    assert not (rem / "trajectories" / "scenario_id=c").exists()
    with remote.mirrored(url):
        pass
    assert (rem / "trajectories" / "scenario_id=c" / "part-0.parquet").read_bytes() == \
        (out / "trajectories" / "scenario_id=c" / "part-0.parquet").read_bytes()


def test_left_work_is_dropped_when_the_remote_changed_meanwhile(tmp_path):
    rem = tmp_path / "remote"
    url = f"file://{rem}"
    with remote.mirrored(url) as out:
        _write(out, "a")
    catalog.trajectories.write_partition(out, "c", _table(3), _fp("c"))
    (rem / "manifest.json").write_text("{}")  # another run wrote in between: it wins
    with remote.mirrored(url) as out:
        assert catalog.trajectories.list_partitions(out) == ["a"]
    assert not (rem / "trajectories" / "scenario_id=c").exists()


def test_quarantine_and_link_happen_on_the_remote(tmp_path):
    rem = tmp_path / "remote"
    with remote.mirrored(f"file://{rem}") as out:
        _write(out, "a")
        src = catalog.trajectories.partition_path(out, "a")
        dst = catalog.trajectories.partition_path(out, "copy")
        store.link_or_copy(src, dst)
        assert (rem / "trajectories/scenario_id=copy/part-0.parquet").read_bytes() == \
            src.read_bytes()
        moved = store.quarantine(src, out)
        q = rem / moved.relative_to(out)
        assert q.exists() and not (rem / "trajectories/scenario_id=a/part-0.parquet").exists()
        assert q.read_bytes() == moved.read_bytes()


# The lock object of an object store, on fsspec's in-process memory:// store (a file://
# folder is locked with flock instead: the lock a plain-path run takes).

def _mem(tmp_path) -> tuple[object, str]:
    import fsspec

    return fsspec.filesystem("memory"), f"/locks/{tmp_path.name}"


def _lock(fs, path: str, **held) -> None:
    fs.pipe_file(f"{path}/.lock", json.dumps({"token": "x" * 32, **held}).encode())


def _held(fs, path: str) -> dict:
    return json.loads(fs.cat_file(f"{path}/.lock"))


def test_a_live_run_s_lock_object_stops_a_second_run(tmp_path, capsys):
    fs, path = _mem(tmp_path)
    _lock(fs, path, host="node-7", pid=4242, heartbeat=time.time() - 5)
    with pytest.raises(LockedError, match=r"in use by another run \(pid 4242 on node-7"):
        with remote.mirrored(f"memory://{path}"):
            pass
    assert _held(fs, path)["host"] == "node-7"  # left alone
    code = main(["run", "traffic", "-w", SMOKE, "--out", f"memory://{path}", "-q"])
    err = capsys.readouterr().err
    assert code == ExitCode.LOCKED and f"memory://{path}" in err and "mirrors" not in err, err


@pytest.mark.parametrize("held", [
    {"host": "node-7", "pid": 4242, "heartbeat": time.time() - 2 * remote_lock.STALE_S},
    {"host": socket.gethostname(), "pid": None, "heartbeat": time.time()},  # pid set below
])
def test_a_dead_run_s_lock_object_is_taken_over(tmp_path, capsys, held):
    fs, path = _mem(tmp_path)
    if held["pid"] is None:  # a process of this host that has ended
        p = subprocess.Popen([sys.executable, "-c", "pass"])
        p.wait()
        held = {**held, "pid": p.pid}
    _lock(fs, path, **held)
    with remote.mirrored(f"memory://{path}") as out:
        assert _held(fs, path)["pid"] == os.getpid()
        _write(out, "a")
    assert "taking over the lock of a dead run" in capsys.readouterr().err
    assert not fs.exists(f"{path}/.lock")
    assert fs.cat_file(f"{path}/trajectories/scenario_id=a/part-0.parquet") == \
        catalog.trajectories.partition_path(out, "a").read_bytes()


def test_a_run_whose_lock_was_taken_uploads_nothing_more(tmp_path, monkeypatch):
    monkeypatch.setattr(remote_lock, "HEARTBEAT_S", 0.05)
    fs, path = _mem(tmp_path)
    with pytest.raises(remote.RemoteError, match="took over the lock"):
        with remote.mirrored(f"memory://{path}") as out:
            _write(out, "a")
            _lock(fs, path, host="node-7", pid=1, heartbeat=time.time())  # taken over
            deadline = time.time() + 5
            while time.time() < deadline:
                time.sleep(0.05)
                catalog.trajectories.write_partition(out, "b", _table(2), _fp("b"))
    assert not fs.exists(f"{path}/trajectories/scenario_id=b")
    assert _held(fs, path)["host"] == "node-7"  # theirs, kept
    # nothing written after the loss: the run still does not end as if all were stored
    fs.rm_file(f"{path}/.lock")
    with pytest.raises(remote.RemoteError, match="took over the lock"):
        with remote.mirrored(f"memory://{path}"):
            _lock(fs, path, host="node-8", pid=1, heartbeat=time.time())
            time.sleep(0.3)


def test_a_file_url_and_a_plain_path_run_exclude_each_other(tmp_path):
    """file:// locks the folder with flock: a plain-path run in another process holds it."""
    rem = tmp_path / "remote"
    rem.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pipeline import store\n"
         f"with store.output_lock({str(rem)!r}):\n print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[2])
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(LockedError, match=f"in use by another run \\(pid {holder.pid}\\)"):
            with remote.mirrored(f"file://{rem}"):
                pass
    finally:
        holder.kill()
        holder.wait()
    with remote.mirrored(f"file://{rem}") as out:  # free again
        _write(out, "a")
    assert (rem / "trajectories" / "scenario_id=a" / "part-0.parquet").exists()


def test_a_local_out_never_goes_through_the_mirror(tmp_path):
    for out in (tmp_path / "x", str(tmp_path / "x"), "runs/x", "~/runs/x"):
        assert not remote.is_url(out)
        with remote.output(out) as local:
            assert local is out
    assert remote.is_url("s3://bucket/prefix") and remote.is_url("file:///abs")


def test_unknown_scheme_missing_package_and_unwritable_location(tmp_path, monkeypatch, capsys):
    with pytest.raises(InputError, match="Protocol not known: nosuch"):
        remote.Mirror("nosuch://x/y")
    with pytest.raises(InputError, match=r"gcs:// scheme needs a package .*gcsfs"):
        remote.Mirror("gcs://bucket/prefix")  # gcsfs is not one of our dependencies
    # s3fs missing: the error names the extra to install
    monkeypatch.setitem(sys.modules, "s3fs", None)
    for proto in ("s3", "s3a"):  # fsspec's cache of imported implementations
        monkeypatch.delitem(sys.modules["fsspec.registry"]._registry, proto, raising=False)
    code = main(["run", "traffic", "-w", SMOKE, "--out", "s3://b/p", "-q"])
    line = capsys.readouterr().err.strip()
    assert code == ExitCode.INPUT and line == (
        "error: --out s3://b/p: the s3:// scheme needs a package that is not installed: "
        "pip install 'cav-energy-pipeline[s3]'"), line
    # a location nobody can write (sysfs refuses new files, even to root)
    code = main(["run", "traffic", "-w", SMOKE, "--out",
                 "file:///sys/pipeline-remote-test", "-q"])
    err = capsys.readouterr().err
    assert code == ExitCode.INPUT and err.count("\n") == 1 and "file:///sys/pipeline" in err, err
    # report on a remote that holds nothing: no such folder, nothing made there
    code = main(["report", "--out", f"file://{tmp_path}/empty"])
    err = capsys.readouterr().err
    assert code == ExitCode.INPUT and "no such output folder" in err, err
