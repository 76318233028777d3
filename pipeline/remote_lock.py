"""The lock of a remote output folder (``--out`` as a URL, pipeline/remote.py).

A ``file://`` folder is locked with ``flock`` on its own ``.lock``: the lock a plain-path run
takes (pipeline.outdir), so the two exclude each other. An object store has no ``flock``: the
run creates a lock object ``<prefix>/.lock`` (JSON: token, host, pid, heartbeat) with a
conditional PUT (``If-None-Match: *``; fsspec's exclusive-create mode ``"xb"``) and refreshes
it every ``HEARTBEAT_S`` from a thread. A second run stops with ``LockedError`` naming the
holder. A lock is a dead run's, and taken over with a warning, when its pid on this host has
ended or it was not refreshed for ``STALE_S``. A run that finds its lock taken over sets
``lost``; the mirror then uploads nothing more (the counterpart of the write fence). Advisory:
a run that cannot refresh for ``STALE_S`` while alive can lose the lock, and a store that
ignores the conditional header lets two simultaneous starts both take it
(docs/howto/remote-output.md).
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

from pipeline import outdir
from pipeline.errors import InputError, LockedError, RemoteError

LOCK_NAME = ".lock"
#: Seconds between lock refreshes, and the age after which a lock is a dead run's.
HEARTBEAT_S = 60.0
STALE_S = 600.0


def first_line(e: BaseException) -> str:
    """``Type: first line`` of an exception, for one-line messages."""
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:200]}" if text else type(e).__name__


class RemoteLock:
    """The lock of the remote folder ``path`` on ``fs`` (named ``url`` in messages)."""

    def __init__(self, fs, path: str, url: str, posix: bool):
        self.fs, self.path, self.url, self.posix = fs, path, url, posix
        self.key = f"{path}/{LOCK_NAME}"
        self.token = uuid.uuid4().hex
        self.lost: str | None = None  # who took the lock over, once this run noticed
        self._flock = None
        self._stop = threading.Event()

    # -- taking and releasing
    def acquire(self) -> None:
        """Take the lock, or raise: ``LockedError`` (held), ``RemoteError`` (cannot write)."""
        try:
            if self.posix:
                Path(self.path).mkdir(parents=True, exist_ok=True)
                lock = outdir.output_lock(Path(self.path))
                lock.__enter__()  # LockedError, InputError (not writable) as for a local --out
                self._flock = lock
                return
            self._acquire_object()
        except (LockedError, InputError):
            raise
        except PermissionError as e:
            raise RemoteError(f"{self.url}: not writable ({first_line(e)}); check the "
                              f"credentials or choose another --out") from None
        except Exception as e:  # noqa: BLE001 - network, credentials, endpoint
            raise RemoteError(f"{self.url}: cannot write the output location "
                              f"({first_line(e)}); check the URL, the credentials and the "
                              f"endpoint, or choose another --out") from None
        threading.Thread(target=self._heartbeat, daemon=True, name="pipeline-remote-lock").start()

    def release(self) -> None:
        self._stop.set()
        if self.posix:
            if self._flock is not None:
                self._flock.__exit__(None, None, None)
                self._flock = None
            return
        try:
            if (self._read() or {}).get("token") == self.token:
                self.fs.rm_file(self.key)
        except Exception as e:  # noqa: BLE001
            print(f"warning: {self.url}: could not remove the lock object ({first_line(e)}); "
                  f"the next run takes it over after {STALE_S:.0f} s", file=sys.stderr)

    # -- the lock object
    def _acquire_object(self) -> None:
        if self._create():
            return
        held = self._read()
        if held is None and self._create():  # released in between
            return
        held = held or {}
        why = self.stale(held)
        if why is None:
            age = time.time() - float(held.get("heartbeat", 0) or 0)
            raise LockedError(
                f"{self.url}: in use by another run (pid {held.get('pid', '?')} on "
                f"{held.get('host', '?')}, lock refreshed {age:.0f} s ago); wait for it to "
                f"finish, or if that run is dead delete {self.url}/{LOCK_NAME} (taken over "
                f"by itself after {STALE_S:.0f} s)")
        print(f"warning: {self.url}: taking over the lock of a dead run ({why})",
              file=sys.stderr)
        self.fs.rm_file(self.key)
        if not self._create():
            raise LockedError(f"{self.url}: another run took the lock just now; wait for it "
                              f"to finish or choose another --out")

    def _record(self) -> bytes:
        return json.dumps({"token": self.token, "host": socket.gethostname(),
                           "pid": os.getpid(), "heartbeat": time.time()}).encode()

    def _read(self) -> dict | None:
        try:
            return json.loads(self.fs.cat_file(self.key))
        except FileNotFoundError:
            return None
        except ValueError:
            return {}  # not ours to read: treated as held by an unknown run

    def _create(self) -> bool:
        """Create the lock object if absent (False: it exists)."""
        try:
            with self.fs.open(self.key, "xb") as f:
                f.write(self._record())
            return True
        except FileExistsError:
            return False
        except (NotImplementedError, ValueError, TypeError):
            # No exclusive create on this backend: check, write, read back (two starts within
            # one round trip can both pass: documented).
            if self.fs.exists(self.key):
                return False
            self.fs.pipe_file(self.key, self._record())
            return (self._read() or {}).get("token") == self.token

    @staticmethod
    def stale(held: dict) -> str | None:
        """Why a lock record is a dead run's, or None when its run may be alive."""
        age = time.time() - float(held.get("heartbeat", 0) or 0)
        if held.get("host") == socket.gethostname() and isinstance(held.get("pid"), int):
            try:
                os.kill(held["pid"], 0)
            except ProcessLookupError:
                return f"pid {held['pid']} on this host has ended"
            except PermissionError:
                pass
        if held and age > STALE_S:
            return (f"pid {held.get('pid', '?')} on {held.get('host', '?')}, no refresh for "
                    f"{age:.0f} s")
        return None

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                held = self._read() or {}
                if held.get("token") != self.token:
                    self.lost = f"pid {held.get('pid', '?')} on {held.get('host', '?')}"
                    return
                self.fs.pipe_file(self.key, self._record())
            except Exception:  # noqa: BLE001 - a missed refresh; the next one may work
                pass
