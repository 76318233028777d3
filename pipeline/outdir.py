"""The output folder (``--out``): checked and created, held by one run at a time, and fenced.

``output_lock`` holds ``DIR/.lock`` (``flock``) for a run; ``fence`` / ``check_fence`` make the
writes of a process a run started (a traffic scenario's process, possibly on another machine)
go ahead only while that run still holds the lock. The dataset writes of :mod:`pipeline.store`
check the fence; ``store`` re-exports these names, so callers need only ``store``.
"""

from __future__ import annotations

import errno
import fcntl
import os
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from pipeline.errors import InputError, LockedError, PipelineError


class FencedError(PipelineError):
    """A write refused because the run that started this process no longer holds the lock."""


def resolve_out(out: str | Path, create: bool = True) -> Path:
    """Check an output folder (``~`` expanded) and create it; ``InputError`` naming the path
    and the problem. Nothing is written on error."""
    text = str(out)
    if not text.strip():
        raise InputError("--out: empty output folder name; give a folder, e.g. --out runs/x")
    root = Path(os.path.expanduser(text))
    if root.exists() and not root.is_dir():
        raise InputError(f"{root}: --out is an existing file, not a folder; choose a folder")
    if not root.exists():
        if not create:
            raise InputError(f"{root}: no such output folder (run the traffic stage first)")
        parent = next((p for p in root.parents if p.exists()), Path("."))
        if not os.access(parent, os.W_OK | os.X_OK):
            raise InputError(f"{root}: cannot create the output folder ({parent} is not "
                             f"writable); choose another --out")
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"{root}: cannot create the output folder ({e.strerror}); "
                             f"choose another --out") from None
    if not os.access(root, os.W_OK | os.X_OK):
        raise InputError(f"{root}: output folder is not writable; fix its permissions or "
                         f"choose another --out")
    return root


_HELD: dict[str, list] = {}  # resolved folder -> [fd, depth]: the lock is re-entrant per process


@contextmanager
def output_lock(root: Path) -> Iterator[None]:
    """Hold ``DIR/.lock`` exclusively (``flock``) for the block; ``LockedError`` at once, naming
    the other run's pid, if another process holds it. Re-entrant within a process (the study
    runner holds it around the stages, which take it again)."""
    key = str(Path(root).resolve())
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    path = Path(root) / ".lock"
    try:
        # O_NOFOLLOW: a .lock that links elsewhere would get that file truncated and our pid
        # written into it (issue 21.9); refuse it instead.
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as e:  # a read-only folder (root passes os.access, not the kernel)
        if e.errno == errno.ELOOP or os.path.islink(path):
            raise InputError(f"{path}: is a symbolic link (to {os.readlink(path)}); the lock "
                             f"file must be a plain file the pipeline made: remove the link "
                             f"or choose another --out") from None
        raise InputError(f"{root}: cannot write in the output folder ({e.strerror}); fix "
                         f"its permissions or choose another --out") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        words = os.pread(fd, 128, 0).decode(errors="replace").split()
        other = words[0] if words else "unknown"
        os.close(fd)
        raise LockedError(f"{root}: in use by another run (pid {other}); wait for it to "
                          f"finish or choose another --out") from None
    token = uuid.uuid4().hex
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()} {token}\n".encode(), 0)
    _HELD[key] = [fd, 1, token]
    try:
        yield
    finally:
        del _HELD[key]
        os.close(fd)  # releases the flock; the file stays (removing it would race)


# ---- the write fence ---------------------------------------------------------------------
# A process that a run starts to write into its folder (a traffic scenario's process) may
# outlive the run (an external cluster's worker, a driver killed with SIGKILL). Every write of
# such a process is fenced: it goes ahead only while the run that started it still holds the
# folder's lock, checked before the temporary file is made and again just before the rename.
# (A new run that took the lock writes its token a few microseconds after taking it: a fenced
# write that lands in exactly that window is the one case this does not stop.)

_FENCE: list[tuple[Path, str]] = []  # (folder, token of the run whose writes are allowed)


def lock_token(root: Path) -> str:
    """The token of this process's hold on ``root``'s lock (``output_lock`` must be held)."""
    held = _HELD.get(str(Path(root).resolve()))
    if held is None:
        raise RuntimeError(f"{root}: lock not held by this process")
    return held[2]


def lock_holder_is(root: Path, token: str) -> bool:
    """Whether ``root``'s lock is held right now by the run of ``token`` (by any process)."""
    try:
        fd = os.open(Path(root) / ".lock", os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:  # held: by whom?
            words = os.pread(fd, 128, 0).decode(errors="replace").split()
            return len(words) >= 2 and words[1] == token
        return False  # nobody holds it: the run that owned the token has ended
    finally:
        os.close(fd)  # also drops the shared lock if it was taken


def fence(root: Path, token: str) -> None:
    """From now on, this process writes under ``root`` only while ``token``'s run holds it."""
    _FENCE[:] = [(Path(root).resolve(), token)]


def check_fence(path: Path) -> None:
    if not _FENCE:
        return
    root, token = _FENCE[0]
    try:
        Path(path).resolve().relative_to(root)
    except ValueError:
        return
    if not lock_holder_is(root, token):
        raise FencedError(f"{root}: the run that started this process no longer holds the "
                          f"folder's lock; {Path(path).name} not written")


# ---- watchers: who else must know of a write (an output folder mirrored elsewhere) --------
# ``--out s3://...`` runs on a local working mirror of the remote folder (pipeline.remote);
# the mirror's watcher copies every dataset file to the remote as soon as it is complete.
# A local --out has no watcher: each call below is one test of an empty list.

_WATCHERS: list = []  # objects with written(path), linked(src, dst), moved(src, dst)


def watch(watcher) -> None:
    _WATCHERS.append(watcher)


def unwatch(watcher) -> None:
    if watcher in _WATCHERS:
        _WATCHERS.remove(watcher)


def notify_written(path: Path) -> None:
    """``path`` was just renamed into place, complete."""
    for w in _WATCHERS:
        w.written(Path(path))


def notify_linked(src: Path, dst: Path) -> None:
    """``dst`` now holds ``src``'s bytes (a hard link or a copy)."""
    for w in _WATCHERS:
        w.linked(Path(src), Path(dst))


def notify_moved(src: Path, dst: Path) -> None:
    """``src`` was moved to ``dst`` (a damaged file into quarantine)."""
    for w in _WATCHERS:
        w.moved(Path(src), Path(dst))
