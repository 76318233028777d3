"""What crosses between the driver and the workers: finished files as bytes, input files by value.

No stage assumes that its workers see the driver's disk (issue 23.2). A worker encodes what
it made as the Parquet file the driver will store (our encodings, page checksums, the
fingerprint in the footer) and returns those bytes; the driver, which alone writes under
``--out`` and holds the folder's lock, checks the footer's fingerprint and writes the bytes
atomically. Bytes on the wire are then bytes on disk (zstd-compressed; a 1 h scenario at
2000 veh/h is about 15 MB), the driver never re-encodes, and a local run and a run on any
cluster store byte-identical files.

Inputs that live on the driver's disk (FMUs, a user's network and route files, trajectory
partitions for the energy stage) travel by value as :class:`ShippedFile` and are written into
the worker's scratch space, named by their content digest, before use.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import schema as schema_mod
from pipeline import store
from pipeline.errors import PipelineError
from pipeline.provenance import METADATA_KEY, Fingerprint


def encode_parquet(table: pa.Table, fingerprint: Fingerprint | None = None,
                   partition: bool = False) -> bytes:
    """``table`` as the bytes of the Parquet file :func:`pipeline.store.write_table_atomic`
    (``partition``: :func:`pipeline.store.write_partition`) would write."""
    if partition and "scenario_id" in table.column_names:
        table = table.drop_columns(["scenario_id"])
    if fingerprint is not None:
        meta = dict(table.schema.metadata or {})
        meta.update(fingerprint.to_metadata())
        table = table.replace_schema_metadata(meta)
    buf = io.BytesIO()
    pq.write_table(table, buf, write_page_checksum=True,
                   **schema_mod.parquet_write_options(table.schema))
    return buf.getvalue()


def footer_fingerprint(data: bytes) -> Fingerprint | None:
    raw = (pq.read_metadata(pa.BufferReader(data)).metadata or {}).get(METADATA_KEY)
    return None if raw is None else Fingerprint.from_json(raw)


def write_encoded(data: bytes, path: Path, expected: Fingerprint | None) -> str:
    """Write a worker's file ``data`` to ``path`` atomically (complete or not at all), after
    checking that its footer carries ``expected`` (a worker of another code version or a
    mixed-up answer is refused, never stored); returns the bytes' SHA-256 for the manifest."""
    if expected is not None and footer_fingerprint(data) != expected:
        raise PipelineError(f"{path}: the worker's file does not carry the fingerprint this "
                            f"run expects (a worker with another version of the pipeline?); "
                            f"not written")
    path = Path(path)
    store.check_fence(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = store.tmp_path(path)
    try:
        with store.open_new(tmp) as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
    store.notify_written(path)  # a remote --out uploads it now (pipeline/remote.py)
    return bytes_digest(data)


def bytes_digest(data: bytes) -> str:
    """:func:`pipeline.store.content_digest` of a file holding ``data``."""
    return "sha256:" + hashlib.sha256(data).hexdigest()[:32]


@dataclass(frozen=True)
class ShippedFile:
    """A file of the driver's disk, by value: its original path (what configs name), bytes and
    digest."""

    path: str
    data: bytes
    sha256: str

    @classmethod
    def read(cls, path: str | Path) -> "ShippedFile":
        data = Path(path).read_bytes()
        return cls(str(path), data, hashlib.sha256(data).hexdigest())

    def materialise(self, root: Path) -> Path:
        """The file under ``root/<digest>/<its name>``, written once per worker (same digest,
        same bytes: a present copy is reused)."""
        dest = Path(root) / self.sha256[:32] / Path(self.path).name
        if not dest.exists():
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
            tmp.write_bytes(self.data)
            os.replace(tmp, dest)
        return dest


def _value(obj):
    return obj


def on_cluster(client, obj, key: str):
    """``obj`` on the cluster as the result of a task that holds it (a future to pass to other
    tasks). Unlike ``scatter``, the scheduler keeps the task, so a worker that dies with the
    only copy costs a re-send, not the run (scattered data has no lineage: a killed worker
    made every chunk that needed it fail as "already forgotten")."""
    import warnings

    with warnings.catch_warnings():
        # "Large object ... in task graph": intended, see above; bounded by the callers
        warnings.simplefilter("ignore", UserWarning)
        return client.submit(_value, obj, key=key, pure=False)

