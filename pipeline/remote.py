"""``--out`` as an fsspec URL (``s3://bucket/prefix``, ``file:///abs/path``): a remote output
folder, worked on through a local mirror.

Every guarantee of an output folder rests on POSIX operations that object stores do not have:
a rename that replaces a file atomically (partitions, the manifest), ``flock`` (the lock and
the write fence), hard links (accepted normalisation trials). So a run does not work on the
remote folder: it works on a local *mirror* of it, where today's code runs unchanged, and the
mirror is kept equal to the remote:

* **At start** (after taking the remote lock) the remote is listed. When it changed since this
  mirror last saw it (another machine ran, an object was replaced or deleted, or the mirror is
  new) the mirror is made equal to it: objects whose version (the ETag on S3; size, mtime and
  inode on a file system) differs from the one recorded are downloaded, mirror files the remote
  no longer has are deleted. So resume, staleness and every checksum check run on exactly the
  remote's bytes. When the remote did not change, what the mirror holds beyond it (a run that
  ended before its last upload) is uploaded instead.
* **During the run** every dataset file is uploaded as soon as its local atomic write is
  complete (pipeline.outdir's watchers: ``store`` notifies each write, link and quarantine), in
  the order written, so the manifest is never uploaded before the files it names. An object
  PUT is atomic (a reader sees the old object or the new one, never half of one); on a
  backend without atomic PUTs (a file system through ``file://``) the upload goes to a
  temporary name and is renamed. A quarantined file is moved on the remote too.
* **At the end** (every exit path but SIGKILL) whatever else changed in the mirror (the report,
  plots, files deleted by a rollback) is uploaded or deleted, the manifest last.

The lock (pipeline/remote_lock.py): ``flock`` on a ``file://`` folder, a lock object with a
heartbeat on an object store; a run that finds its lock taken over uploads nothing more.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import sys
import threading
import uuid
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Iterator

from pipeline import catalog, outdir, store
from pipeline.errors import InputError, PipelineError, RemoteError
from pipeline.paths import CACHE_ROOT, DIST_NAME
from pipeline.remote_lock import LOCK_NAME, RemoteLock, first_line as _first_line

#: ``scheme://`` at the start of ``--out``: a URL. A plain path never goes through fsspec.
_URL_RE = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
#: Schemes whose package is one of this project's extras (pyproject.toml).
EXTRAS = {"s3": "s3", "s3a": "s3"}
#: Object stores: a PUT makes the whole object appear at once (S3, GCS, Azure, memory).
ATOMIC_PUT = {"s3", "s3a", "gs", "gcs", "abfs", "abfss", "az", "memory"}
#: Objects downloaded per call at start (one call fetches them concurrently on S3).
PULL_BATCH = 64
MANIFEST_NAME = catalog.manifest.relpath
#: The mirrors of every URL (one folder each); PIPELINE_MIRROR_DIR moves them.
MIRROR_ROOT = Path(os.environ.get("PIPELINE_MIRROR_DIR") or CACHE_ROOT / "mirrors")

#: Mirror folder -> URL, for messages (kept after the run: errors are printed after it).
SHOWN: dict[str, str] = {}


def is_url(out) -> bool:
    return isinstance(out, str) and _URL_RE.match(out) is not None


def display(text: str) -> str:
    """``text`` with every mirror folder replaced by its URL (for messages)."""
    for root, url in SHOWN.items():
        text = text.replace(root, url)
    return text


def output(out, create: bool = True):
    """A context giving the local folder to run on: ``out`` itself for a plain path (no
    change, nothing of this module runs), the synchronised mirror for a URL."""
    if not is_url(out):
        return nullcontext(out)
    return mirrored(str(out), create)


def _filesystem(url: str):
    import fsspec  # a dependency of dask

    scheme = _URL_RE.match(url).group(1).lower()
    try:
        return fsspec.core.url_to_fs(url)
    except ImportError as e:
        hint = (f"pip install '{DIST_NAME}[{EXTRAS[scheme]}]'" if scheme in EXTRAS else
                f"{e} (fsspec)")
        raise InputError(f"--out {url}: the {scheme}:// scheme needs a package that is not "
                         f"installed: {hint}") from None
    except ValueError as e:
        raise InputError(f"--out {url}: {e}; use a local folder or an fsspec URL such as "
                         f"s3://bucket/prefix") from None


def _version(info: dict) -> str:
    """What changes whenever an object is rewritten: its ETag, else size, mtime and inode."""
    for key in ("ETag", "etag", "md5Hash", "content_md5"):
        if info.get(key):
            return f"{key}:{info[key]}"
    when = info.get("mtime") or info.get("LastModified") or info.get("created")
    return json.dumps([info.get("size"), str(when), info.get("ino")])


def _identity(st: os.stat_result) -> list:
    # Files of the mirror are only ever replaced by a rename (a new inode) or moved: any new
    # bytes change this.
    return [st.st_size, st.st_mtime_ns, st.st_ino]


class Mirror:
    """A remote output folder and its local mirror (module docstring). Use :func:`mirrored`."""

    def __init__(self, url: str):
        self.fs, self.path = _filesystem(url)
        self.path = self.path.rstrip("/")
        self.url = self.fs.unstrip_protocol(self.path)
        protocols = self.fs.protocol if isinstance(self.fs.protocol, tuple) else (self.fs.protocol,)
        self.atomic_put = bool(set(protocols) & ATOMIC_PUT)
        # file://: a real folder, with flock: the very lock a plain-path run takes, so the
        # two exclude each other (a lock object there would be the flock file's namesake).
        self.posix = bool(set(protocols) & {"file", "local"})
        self.lock = RemoteLock(self.fs, self.path, self.url, self.posix)
        key = hashlib.sha256(self.url.encode()).hexdigest()[:20]
        self.home = MIRROR_ROOT / key
        self.root = self.home / "out"        # the output folder the stages run on
        self.journal = self.home / "sync.jsonl"  # what was last seen / put on the remote
        self.index: dict[str, dict] = {}
        self.uploads = self.downloads = self.deletes = 0
        self._mutex = threading.RLock()

    # -- remote names
    def key(self, rel: str) -> str:
        return f"{self.path}/{rel}"

    def rel(self, local: Path) -> str | None:
        """``local``'s path under the mirror, or None (outside it, or never synchronised)."""
        try:
            rel = Path(os.path.abspath(local)).relative_to(self.root_abs).as_posix()
        except ValueError:
            return None
        return None if self._excluded(rel) else rel

    @staticmethod
    def _excluded(rel: str) -> bool:
        """Lock files (the folder's and the normalisation trials' own, ``normalisation/.lock``)
        and temporaries are the mirror's, never the remote's."""
        name = rel.rsplit("/", 1)[-1]
        return name == LOCK_NAME or store.is_temporary(name)

    # -- opening and closing
    def open(self, create: bool) -> None:
        """List, lock, synchronise (the mirror folder exists: :func:`mirrored` made it)."""
        (self.home / "url.txt").write_text(self.url + "\n")  # for a person in the cache
        self.root_abs = Path(os.path.abspath(self.root))
        listing = self._list()  # before the lock: a location that is not there stays so
        if not create and not listing:
            raise InputError(f"{self.url}: no such output folder (run the traffic stage first)")
        self.lock.acquire()
        try:
            self._start(self._list())  # listed again: nothing may change it now
        except BaseException:
            self.lock.release()
            raise
        outdir.watch(self)

    def close(self, failed: bool) -> None:
        outdir.unwatch(self)
        try:
            self._check_held()  # a run that lost its lock does not end as if all were stored
            self.push()
        except PipelineError as e:
            if not failed:
                raise
            print(f"warning: {self.url}: {e}", file=sys.stderr)  # do not hide the first error
        finally:
            self.lock.release()

    def _list(self) -> dict[str, str]:
        """``{path under the folder: version}`` of every remote object (lock, temporaries
        aside). ``RemoteError`` when the location cannot be listed."""
        try:
            self.fs.invalidate_cache()
            found = self.fs.find(self.path, detail=True, withdirs=False)
        except FileNotFoundError as e:  # e.g. the bucket does not exist
            raise RemoteError(f"{self.url}: {_first_line(e)}; create it first or choose another "
                              f"--out") from None
        except Exception as e:  # noqa: BLE001 - network, credentials, endpoint
            raise RemoteError(f"{self.url}: cannot list the output location ({_first_line(e)}); "
                              f"check the URL, the credentials and the endpoint "
                              f"(AWS_ENDPOINT_URL for an S3-compatible store)") from None
        out = {}
        prefix = self.path + "/"
        for name, info in found.items():
            name = name.rstrip("/")
            if not name.startswith(prefix) or info.get("type") == "directory":
                continue
            rel = name[len(prefix):]
            if not self._excluded(rel):
                out[rel] = _version(info)
        return out

    # -- the journal: per file, the remote version and the mirror file last synchronised
    def _read_journal(self) -> None:
        self.index = {}
        if not self.journal.exists():
            return
        for line in self.journal.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a line cut by a crash: that file is compared again
            if rec.get("remote") is None:
                self.index.pop(rec["rel"], None)
            else:
                self.index[rec["rel"]] = rec

    def _record(self, rel: str, remote: str | None, local: list | None) -> None:
        rec = {"rel": rel, "remote": remote, "local": local}
        if remote is None:
            self.index.pop(rel, None)
        else:
            self.index[rel] = rec
        with open(self.journal, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def _compact(self) -> None:
        tmp = self.journal.with_name(f".{self.journal.name}.{uuid.uuid4().hex}")
        tmp.write_text("".join(json.dumps(r) + "\n" for _, r in sorted(self.index.items())))
        os.replace(tmp, self.journal)

    # -- synchronisation
    def _scan(self) -> dict[str, list]:
        out = {}
        for d, dirs, files in os.walk(self.root):
            for name in files:
                p = Path(d) / name
                rel = p.relative_to(self.root).as_posix()
                if not self._excluded(rel):
                    out[rel] = _identity(p.stat())
        return out

    def _start(self, listing: dict[str, str]) -> None:
        self._read_journal()
        changed = (any(self.index.get(rel, {}).get("remote") != v for rel, v in listing.items())
                   or any(rel not in listing for rel in self.index))
        if changed:
            self.pull(listing)
        else:
            self.push()  # the remote is as we left it: what the mirror holds beyond it is ours
        self._compact()

    def pull(self, listing: dict[str, str]) -> None:
        """Make the mirror equal to the remote (listing: ``{rel: version}``)."""
        local = self._scan()
        todo = [rel for rel, version in sorted(listing.items())
                if not ((rec := self.index.get(rel)) and rec["remote"] == version
                        and local.get(rel) == rec["local"])]
        # In batches, each one call: s3fs fetches a batch's objects concurrently (a new
        # machine's first run downloads the whole folder, one round trip each otherwise).
        for i in range(0, len(todo), PULL_BATCH):
            batch = todo[i:i + PULL_BATCH]
            tmps = []
            for rel in batch:
                dest = self.root / rel
                dest.parent.mkdir(parents=True, exist_ok=True)
                tmps.append(store.tmp_path(dest))
            try:
                self.fs.get([self.key(rel) for rel in batch], [str(t) for t in tmps])
                for rel, tmp in zip(batch, tmps):
                    os.replace(tmp, self.root / rel)  # complete, or not there
                    self.downloads += 1
                    self._record(rel, listing[rel], _identity((self.root / rel).stat()))
            except Exception as e:  # noqa: BLE001
                raise RemoteError(f"{self.url}: cannot download {len(batch)} object(s) from "
                                  f"{batch[0]} on ({_first_line(e)})") from None
            finally:
                for tmp in tmps:
                    tmp.unlink(missing_ok=True)
        for rel in sorted(set(local) - set(listing)):  # not on the remote: not the folder's
            (self.root / rel).unlink(missing_ok=True)
            self.index.pop(rel, None)

    def push(self) -> None:
        """Upload what changed in the mirror since it was last synchronised, delete on the
        remote what the mirror no longer holds; the manifest last."""
        with self._mutex:
            local = self._scan()
            todo = [rel for rel, ident in local.items()
                    if (self.index.get(rel) or {}).get("local") != ident]
            for rel in sorted(todo, key=lambda r: (r == MANIFEST_NAME, r)):
                if rel != MANIFEST_NAME:
                    self._put(rel)
            for rel in sorted(set(self.index) - set(local)):
                self._delete(rel)
            if MANIFEST_NAME in todo:
                self._put(MANIFEST_NAME)

    def _check_held(self) -> None:
        if self.lock.lost is not None:
            raise RemoteError(f"{self.url}: another run ({self.lock.lost}) took over the lock; this "
                              f"run uploads nothing more (what it finished is in its mirror, "
                              f"{self.root})")

    def _put(self, rel: str, copy_of: str | None = None) -> None:
        self._check_held()
        local = self.root / rel
        try:
            ident = _identity(local.stat())
        except FileNotFoundError:
            return  # moved or replaced since: its successor is uploaded by its own event
        key = self.key(rel)
        try:
            # The same bytes already on the remote (a link, a quarantine): a server-side copy.
            if self.atomic_put:
                if copy_of is not None:
                    self.fs.copy(self.key(copy_of), key)
                else:
                    self.fs.put_file(str(local), key)
            else:  # write elsewhere, then rename: never a half-written file at ``key``
                parent = key.rsplit("/", 1)[0]
                self.fs.makedirs(parent, exist_ok=True)
                tmp = str(store.tmp_path(Path(key)))  # a name cleanup knows
                if copy_of is not None:
                    self.fs.copy(self.key(copy_of), tmp)
                else:
                    self.fs.put_file(str(local), tmp)
                self.fs.mv(tmp, key)
            self.fs.invalidate_cache(key)
            version = _version(self.fs.info(key))
        except Exception as e:  # noqa: BLE001
            raise RemoteError(f"{self.url}: cannot upload {rel} ({_first_line(e)}); what is "
                              f"finished stays in the mirror {self.root} and is uploaded by "
                              f"the next run") from None
        self.uploads += 1
        self._record(rel, version, ident)

    def _delete(self, rel: str) -> None:
        self._check_held()
        try:
            self.fs.rm_file(self.key(rel))
        except FileNotFoundError:
            pass
        except Exception as e:  # noqa: BLE001
            raise RemoteError(f"{self.url}: cannot delete {rel} ({_first_line(e)})") from None
        self.deletes += 1
        self._record(rel, None, None)

    # -- the watcher interface (pipeline.outdir): called by store after each write
    def written(self, path: Path) -> None:
        rel = self.rel(path)
        if rel is not None:
            with self._mutex:
                self._put(rel)

    def linked(self, src: Path, dst: Path) -> None:
        rel, src_rel = self.rel(dst), self.rel(src)
        if rel is None:
            return
        with self._mutex:
            rec = self.index.get(src_rel) if src_rel else None
            try:
                same = rec is not None and rec["local"] == _identity(Path(dst).stat())
            except FileNotFoundError:
                same = False
            self._put(rel, copy_of=src_rel if same else None)

    def moved(self, src: Path, dst: Path) -> None:
        src_rel, rel = self.rel(src), self.rel(dst)
        with self._mutex:
            if rel is not None:
                rec = self.index.get(src_rel) if src_rel else None
                try:  # moved within the mirror: the same inode, so the record still fits
                    same = rec is not None and rec["local"] == _identity(Path(dst).stat())
                except FileNotFoundError:
                    same = False
                self._put(rel, copy_of=src_rel if same else None)
            if src_rel is not None and src_rel in self.index:
                self._delete(src_rel)


class _ShowURL(logging.Filter):
    """Progress lines name the remote folder by its URL, not by its mirror."""

    def filter(self, record: logging.LogRecord) -> bool:
        if SHOWN:
            record.msg, record.args = display(record.getMessage()), ()
        return True


_LOG_FILTER = _ShowURL()


@contextmanager
def mirrored(url: str, create: bool = True) -> Iterator[Path]:
    """Run on the remote output ``url`` through its local mirror (module docstring): yields
    the mirror folder. The local folder lock is held around it (a second run on this host
    stops at once), the remote lock inside it."""
    m = Mirror(url)
    m.home.mkdir(parents=True, exist_ok=True)
    m.root.mkdir(exist_ok=True)
    SHOWN[str(m.root)] = m.url
    log = logging.getLogger("pipeline")  # pipeline.progress's logger
    log.addFilter(_LOG_FILTER)
    try:
        with outdir.output_lock(m.root):
            m.open(create)
            failed = True
            try:
                yield m.root
                failed = False
            finally:
                m.close(failed)
    finally:
        log.removeFilter(_LOG_FILTER)
