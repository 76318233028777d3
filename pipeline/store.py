"""Dataset I/O at the edges: atomic, checksummed Parquet partitions, fingerprints, the manifest
and resume bookkeeping; the output folder's lock and write fence (:mod:`pipeline.outdir`) too.

A partition is written to a temporary file in its final directory and renamed into place, so
a partition file that exists is complete: a run killed mid-write leaves at most a temporary
named ``.<name>.<32 hex>.pipeline-tmp``, which the next run removes (only such names, and only
inside this program's own dataset folders: nothing else under ``--out`` is ever deleted).
Every file is written with Parquet page checksums (CRC32) and read with their verification, so
damaged bytes are an error (:class:`pipeline.errors.CorruptPartitionError`), never numbers: the
damaged file is moved to ``DIR/quarantine/`` (never deleted) and recomputed by the next run.
Each file carries the :class:`pipeline.provenance.Fingerprint` of what made it in its
key-value metadata; the folder's manifest (:mod:`pipeline.catalog`, which names every dataset)
mirrors them.

Which file is which dataset (names, folders, schemas) is :mod:`pipeline.catalog`'s; this
module only knows partition folders (``<dataset>/scenario_id=<id>/part-0.parquet``) and
``DIR/quarantine/``, where damaged files are moved.
"""

from __future__ import annotations

import errno
import json
import os
import platform
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from pipeline import schema as schema_mod
from pipeline.errors import CorruptPartitionError, ExitCode, InputError, PipelineError
from pipeline.provenance import METADATA_KEY, Fingerprint, file_sha256
# The output folder's lock and write fence live in pipeline.outdir; the stages reach them, as
# every other dataset operation, through this module.
from pipeline.outdir import (FencedError, check_fence, fence, lock_holder_is,  # noqa: F401
                             lock_token, notify_linked, notify_moved, notify_written,
                             output_lock, resolve_out)

PART_NAME = "part-0.parquet"


TMP_SUFFIX = ".pipeline-tmp"
# Exactly the names tmp_path() makes: a user's ".notes.tmp" or another tool's file never matches.
_TMP_RE = re.compile(r"^\..+\.[0-9a-f]{32}" + re.escape(TMP_SUFFIX) + "$")
QUARANTINE = "quarantine"


def is_temporary(name: str) -> bool:
    """Whether a file name is one :func:`tmp_path` makes (a write in progress, or a killed one's)."""
    return _TMP_RE.match(name) is not None


def partition_dir(root: Path, dataset: str, scenario_id: str) -> Path:
    return Path(root) / dataset / f"scenario_id={scenario_id}"


def partition_path(root: Path, dataset: str, scenario_id: str) -> Path:
    return partition_dir(root, dataset, scenario_id) / PART_NAME


def tmp_path(path: Path) -> Path:
    """A temporary sibling of ``path`` with a name only this program makes."""
    path = Path(path)
    return path.with_name(f".{path.name}.{uuid.uuid4().hex}{TMP_SUFFIX}")


def open_new(path: Path):
    """``path`` created for writing, never through a link: O_EXCL (a file or link already there
    is an error, not overwritten) and O_NOFOLLOW. A temporary's name is random, so something in
    the way was put there on purpose: refused (issue 21.9)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC,
                     0o644)
    except FileExistsError:
        kind = "a symbolic link" if os.path.islink(path) else "a file"
        raise InputError(f"{path}: {kind} is in the way of a new temporary file; the pipeline "
                         f"never writes through a path it did not make: remove it") from None
    return os.fdopen(fd, "wb")


def write_table_atomic(table: pa.Table, path: Path,
                       fingerprint: Fingerprint | None = None) -> None:
    """Write ``table`` to ``path`` so that the file either exists complete or not at all,
    with page checksums and (if given) the fingerprint in the key-value metadata."""
    path = Path(path)
    check_fence(path)  # before anything appears on disk, the folder included
    path.parent.mkdir(parents=True, exist_ok=True)
    if fingerprint is not None:
        meta = dict(table.schema.metadata or {})
        meta.update(fingerprint.to_metadata())
        table = table.replace_schema_metadata(meta)
    tmp = tmp_path(path)
    try:
        # Encodings per column type (pipeline/schema.py: dictionary strings, split floats, zstd).
        with open_new(tmp) as f:
            pq.write_table(table, f, write_page_checksum=True,
                           **schema_mod.parquet_write_options(table.schema))
        check_fence(path)  # again: the run may have ended while this file was written
        os.replace(tmp, path)  # rename: a link at ``path`` is replaced, its target untouched
    finally:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
    notify_written(path)


def write_partition(root: Path, dataset: str, scenario_id: str, table: pa.Table,
                    fingerprint: Fingerprint | None = None) -> Path:
    """Atomically write one scenario's partition of ``dataset``.

    The partition column is carried by the directory name (hive style), so it is dropped from
    the file to avoid a type clash between the directory key and the column on read.
    """
    if "scenario_id" in table.column_names:
        table = table.drop_columns(["scenario_id"])
    path = partition_path(root, dataset, scenario_id)
    write_table_atomic(table, path, fingerprint)
    return path


def link_or_copy(src: Path, dst: Path) -> str:
    """Make ``dst`` hold ``src``'s bytes, atomically, storing them once where the file system
    allows: a hard link (``"link"``), else a copy (``"copy"``: no hard links across devices or
    on some network file systems). Both files are complete or absent at every instant; a
    later rewrite of either (always a rename of a new file) never changes the other."""
    dst = Path(dst)
    check_fence(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(dst)
    try:
        try:
            os.link(src, tmp, follow_symlinks=False)
            how = "link"
        except OSError as e:
            if e.errno not in (errno.EXDEV, errno.EPERM, errno.EOPNOTSUPP, errno.EMLINK,
                               errno.ENOTSUP):
                raise
            with open(src, "rb") as f, open_new(tmp) as g:
                shutil.copyfileobj(f, g, 1 << 20)
            how = "copy"
        os.replace(tmp, dst)
    finally:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
    notify_linked(src, dst)
    return how


def remove_stale_temporaries(root: Path, dataset_dirs: tuple[str, ...]) -> int:
    """Delete temporaries left by an interrupted run of this program; returns how many.

    Only names made by :func:`tmp_path`, only in ``DIR`` itself and the dataset folders
    ``dataset_dirs`` (relative to DIR; the catalog knows them) one partition level deep: a
    user's files and other tools' temporaries are left alone. Call it with the folder's lock
    held, so no other run of ours is writing there."""
    root = Path(root)
    dirs = [root]
    for name in dataset_dirs:
        d = root / name
        if d.is_dir():
            dirs.append(d)
            dirs.extend(p for p in d.iterdir() if p.is_dir() and p.name.startswith("scenario_id="))
    n = 0
    for d in dirs:
        for f in d.iterdir():
            if f.is_file() and _TMP_RE.match(f.name):
                f.unlink(missing_ok=True)
                n += 1
    return n


def has_partition(root: Path, dataset: str, scenario_id: str) -> bool:
    return partition_path(root, dataset, scenario_id).exists()


# ---- checked reads -----------------------------------------------------------------------

def verify_file(path: Path) -> str | None:
    """Why ``path`` is not a readable, checksum-clean Parquet file, or None if it is."""
    try:
        pq.ParquetFile(path, page_checksum_verification=True).read()
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure to decode is damage
        return f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"
    return None


def quarantine(path: Path, root: Path | None = None) -> Path:
    """Move a damaged file to ``DIR/quarantine/<its path under DIR>.<time>`` (never delete).

    ``root`` is DIR; without it, DIR is the folder above a partition's dataset folder, or the
    file's own folder (the catalog's readers give it for every other per-scenario file)."""
    path = Path(path)
    if root is None:  # a partition's output folder is above its dataset folder
        root = path.parent
        if root.name.startswith("scenario_id="):
            root = root.parent.parent
    try:
        rel = path.resolve().relative_to(Path(root).resolve())
    except ValueError:
        rel = Path(path.name)
    dest = Path(root) / QUARANTINE / f"{rel}.{time.strftime('%Y%m%dT%H%M%S')}"
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(path), dest)
    notify_moved(path, dest)
    return dest


def corrupt(path: Path, reason: str, root: Path | None = None) -> CorruptPartitionError:
    """Quarantine ``path`` and return the error to raise."""
    moved = quarantine(path, root) if Path(path).exists() else None
    return CorruptPartitionError(path, reason, moved)


def read_table(path: Path, root: Path | None = None, **kwargs) -> pa.Table:
    """``pq.read_table`` with page checksums verified; a damaged file is quarantined (under
    ``root``, see :func:`quarantine`) and raised as ``CorruptPartitionError`` (a bad filter or
    column stays a plain error)."""
    try:
        return pq.read_table(path, page_checksum_verification=True, **kwargs)
    except FileNotFoundError:
        raise
    except Exception as exc:
        reason = verify_file(path)
        if reason is None:
            raise
        raise corrupt(path, reason, root) from exc


def read_fingerprint(path: Path, root: Path | None = None) -> Fingerprint | None:
    """The fingerprint stored in a Parquet file's footer (None: written without one).

    A footer that cannot be decoded quarantines the file (``CorruptPartitionError``)."""
    try:
        meta = pq.read_metadata(path).metadata or {}
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise corrupt(path, f"footer: {type(exc).__name__}: {str(exc)[:120]}", root) from exc
    raw = meta.get(METADATA_KEY)
    if raw is None:
        return None
    try:
        return Fingerprint.from_json(raw)
    except (ValueError, TypeError) as exc:
        raise corrupt(path, f"unreadable fingerprint: {exc}", root) from exc


def read_dataset(root: Path, dataset: str, columns: list[str] | None = None,
                 filter_expr: Any = None) -> pd.DataFrame:
    """Read a hive-partitioned dataset (``scenario_id`` restored as a string column)."""
    path = Path(root) / dataset
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset (run the stage that writes it first)")
    part = ds.partitioning(pa.schema([("scenario_id", pa.string())]), flavor="hive")
    fmt = ds.ParquetFileFormat(default_fragment_scan_options=ds.ParquetFragmentScanOptions(
        page_checksum_verification=True))
    # Only our partition files: a user's file in the folder (notes, a CSV) is not data.
    files = [str(f) for f in sorted(path.glob(f"scenario_id=*/{PART_NAME}"))]
    if not files:
        schema = getattr(schema_mod, dataset.upper(), None)
        empty = schema.empty_table().to_pandas() if isinstance(schema, pa.Schema) else pd.DataFrame()
        if columns is not None:
            empty = empty.reindex(columns=columns)
        return empty
    dset = ds.dataset(files, format=fmt, partitioning=part, partition_base_dir=str(path),
                      exclude_invalid_files=False)
    try:
        return dset.to_table(columns=columns, filter=filter_expr).to_pandas()
    except Exception:
        # Name (and move aside) the damaged file rather than fail on the whole dataset.
        for f in sorted(path.glob(f"scenario_id=*/{PART_NAME}")):
            reason = verify_file(f)
            if reason is not None:
                raise corrupt(f, reason, Path(root)) from None
        raise


def read_partition(root: Path, dataset: str, scenario_id: str,
                   columns: list[str] | None = None) -> pd.DataFrame:
    # partitioning=None: the directory name is not parsed (the id is known, added below)
    df = read_table(partition_path(root, dataset, scenario_id), columns=columns,
                    partitioning=None).to_pandas()
    if columns is None or "scenario_id" in columns:
        df.insert(0, "scenario_id", scenario_id)
    return df


def list_partitions(root: Path, dataset: str) -> list[str]:
    """Scenario ids with a complete partition of ``dataset``, sorted."""
    path = Path(root) / dataset
    if not path.exists():
        return []
    return sorted(
        d.name.split("=", 1)[1]
        for d in path.iterdir()
        if d.is_dir() and d.name.startswith("scenario_id=") and (d / PART_NAME).exists()
    )


class MissingPartitionError(PipelineError):
    """An input partition the folder says exists is missing, quarantined or changed after it
    was written; the message names the stage that recomputes it. ``args``: (message, code)."""

    def __init__(self, message: str, exit_code: int = ExitCode.STALE):
        super().__init__(message, int(exit_code))
        self.exit_code = ExitCode(int(exit_code))

    def __str__(self) -> str:
        return self.args[0]


def content_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (what ``checksums`` in the manifest holds)."""
    return file_sha256(path)


def partition_checksum(root: Path, dataset: str, scenario_id: str) -> dict[str, str]:
    """``{path under DIR: content digest}`` of a partition file just written (for the manifest)."""
    path = partition_path(root, dataset, scenario_id)
    return {str(path.relative_to(root)): content_digest(path)}


def quarantined(root: Path, rel: str) -> list[Path]:
    """Files of ``rel`` (a path under DIR) that were moved to ``DIR/quarantine/``."""
    q = Path(root) / QUARANTINE / rel
    return sorted(q.parent.glob(q.name + ".*")) if q.parent.is_dir() else []


def versions() -> dict[str, str]:
    """Versions of the components that determine results, for the manifest."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("cav-energy-pipeline", "libsumo", "osqp", "fmpy", "numpy", "pandas", "pyarrow",
                "dask", "distributed"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def write_json_atomic(obj: Any, path: Path, indent: int | None = 2) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    try:
        with open_new(tmp) as f:
            f.write((json.dumps(obj, indent=indent, sort_keys=True, default=str) + "\n").encode())
        os.replace(tmp, path)
    finally:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
    notify_written(path)


def write_text_atomic(text: str, path: Path) -> None:
    """``path`` holds ``text`` complete or not at all (a temporary made like every other)."""
    path = Path(path)
    tmp = tmp_path(path)
    try:
        with open_new(tmp) as f:
            f.write(text.encode())
        os.replace(tmp, path)
    finally:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
    notify_written(path)


def read_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())
