"""What ``--out s3://...`` costs (issue 23.2): the smoke workflow's traffic and energy stages
to a local folder and to S3 (moto's S3 HTTP server on this machine), then the two resumes: from
the same machine (a warm mirror) and from a new one (a cold mirror downloads everything).

Printed: each run's wall time, the time spent in remote I/O (listing, uploads, downloads, the
lock) and its share, the number of objects and bytes moved. moto on localhost has no network
latency: against real S3 add about one round trip (tens of ms) per upload (two requests: the
PUT and the HEAD that reads its ETag), paid on the client's thread while the workers compute.

Usage: python benchmarks/bench_remote_out.py [--set KEY=VALUE ...] [--out /tmp/bench_remote_out]
(default: workflows/smoke.toml at study.duration_s=150, its two scenarios, 2 workers)
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

from pipeline import remote
from pipeline.cli import main

ROOT = Path(__file__).resolve().parents[1]
TIMED = ("_list", "_put", "_delete", "pull", "_lock", "_unlock")


class Meter:
    """Time spent in the mirror's remote calls, and what they moved."""

    def __init__(self):
        self.s = self.put_s = 0.0
        self.bytes_up = self.bytes_down = 0
        for name in TIMED:
            orig = getattr(remote.Mirror, name)
            setattr(remote.Mirror, name, self._timed(orig, name))

    def _timed(self, fn, name):
        meter = self

        def wrapped(self, *a, **kw):
            t = time.perf_counter()
            try:
                return fn(self, *a, **kw)
            finally:
                dt = time.perf_counter() - t
                meter.s += dt  # none of these calls another of them
                if name == "_put":
                    meter.put_s += dt
        return wrapped

    def reset(self) -> None:
        self.s = self.put_s = 0.0


def _stage_runs(argv_tail: list[str], out: str) -> float:
    t = time.perf_counter()
    for stage in ("traffic", "energy"):
        code = main(["run", stage, *argv_tail, "--out", out])
        if code not in (0, 3):
            raise SystemExit(f"{stage} to {out}: exit {code}")
    return time.perf_counter() - t


def main_(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="/tmp/bench_remote_out")
    args = ap.parse_args(argv)
    from moto.server import ThreadedMotoServer
    import s3fs

    base = Path(args.out)
    shutil.rmtree(base, ignore_errors=True)
    base.mkdir(parents=True)
    srv = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    srv.start()
    host, port = srv.get_host_and_port()
    os.environ.update(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench",
                      AWS_DEFAULT_REGION="us-east-1", AWS_ENDPOINT_URL=f"http://{host}:{port}")
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.mkdir("bench")
    overrides = args.overrides or ["study.duration_s=150"]
    tail = ["-w", str(ROOT / "workflows" / "smoke.toml"), "--workers", str(args.workers), "-q"]
    for o in overrides:
        tail += ["--set", o]
    url = "s3://bench/run"
    meter = Meter()
    counts = {}
    orig_put, orig_get = remote.Mirror._put, remote.Mirror.pull

    def put(self, rel, copy_of=None):
        counts["up"] = counts.get("up", 0) + 1
        p = self.root / rel
        meter.bytes_up += p.stat().st_size if p.exists() else 0
        return orig_put(self, rel, copy_of)

    def pull(self, listing):
        before = dict(self.index)
        orig_get(self, listing)
        got = [rel for rel, rec in self.index.items() if before.get(rel) != rec]
        counts["down"] = counts.get("down", 0) + len(got)
        meter.bytes_down += sum((self.root / rel).stat().st_size for rel in got)
    remote.Mirror._put, remote.Mirror.pull = put, pull
    try:
        t_local = _stage_runs(tail, str(base / "local"))
        print(f"local folder:        {t_local:6.1f} s  (traffic + energy)")
        rows = []
        for label, cold in (("S3, first run", False), ("S3, resume, same machine", False),
                            ("S3, resume, new machine", True)):
            if cold:
                shutil.rmtree(base / "mirrors", ignore_errors=True)
            remote.MIRROR_ROOT = base / "mirrors"
            meter.reset()
            counts.clear()
            meter.bytes_up = meter.bytes_down = 0
            t = _stage_runs(tail, url)
            rows.append((label, t, meter.s, counts.get("up", 0), meter.bytes_up,
                         counts.get("down", 0), meter.bytes_down, meter.put_s))
        for label, t, io_s, up, b_up, down, b_down, put_s in rows:
            print(f"{label + ':':26s}{t:6.1f} s  remote I/O {io_s:5.2f} s "
                  f"({100 * io_s / t:4.1f} %), {up} uploads {b_up / 1e6:.2f} MB "
                  f"({1e3 * put_s / max(up, 1):.0f} ms each), {down} downloads "
                  f"{b_down / 1e6:.2f} MB")
        print(f"S3 / local, first run: {rows[0][1] / t_local:.2f}x (shared machine: compare the "
              f"remote I/O share, not the wall times)")
    finally:
        srv.stop()


if __name__ == "__main__":
    main_()
