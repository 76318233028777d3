"""Speed traces from elsewhere: SUMO FCD output, CSV / Parquet files, EPA cycle files.

``pipeline run energy --trajectories PATH`` and ``pipeline energy cycle FILE`` accept

* our Parquet dataset (a folder with ``trajectories/scenario_id=*/``, or such a folder itself);
* SUMO floating-car-data output (``sumo --fcd-output``, XML ``<fcd-export><timestep time=..>
  <vehicle id=.. speed=.. pos=.. x=.. y=.. lane=../></timestep>``, plain or ``.xml.gz``), from
  any network, read with sumolib (:func:`read_fcd`);
* CSV or Parquet tables with at least ``time_s`` and ``speed_mps`` (optional ``vehicle_id``,
  ``scenario_id``, ``position_m``, ``driver``);
* EPA cycle CSVs (``cycSecs``, ``cycMps``, as in ``vehicle_models/cycles/``).

Checks (one line naming the file, column, vehicle and what was expected; exit code 2): the
required columns, finite values, speeds >= 0 and below 100 m/s (a trace in km/h or mph read as
m/s shows up here), time increasing per vehicle.

Resampling rule (:func:`resample`): a trace whose time steps are not all equal to the
powertrain step ``step_s`` (within 0.1 %) is linearly interpolated in time onto the grid
``t0, t0 + step_s, ...`` up to its last sample; the interpolated speed is the straight line
between the two neighbouring samples, so distance (the trapezoidal integral) and mean
accelerations between original samples are preserved. Gaps longer than ``MAX_GAP_S`` are
rejected rather than bridged: a straight line over a long gap invents a drive. What was done
is reported per file (:class:`TraceReport`).

Position: FCD's ``pos`` is the position on the current lane, which restarts on every edge, so
the distance along the route is integrated from speed (trapezoid) instead; external traces are
evaluated whole (no control-volume clipping: their road is not ours).
"""

from __future__ import annotations

import dataclasses
import gzip
import math
import xml.etree.ElementTree as ET
import xml.sax
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import sumolib

from pipeline import catalog, store
from pipeline.energy.cycle import KINETIC_POWER_MAX_W_PER_KG, CycleRules
from pipeline.errors import InputError, TraceError
from pipeline.schema import TRAJECTORY

MAX_SPEED_MPS = 100.0  # 360 km/h: above it, the unit is almost certainly not m/s
# Bound on |dv/dt| of an external trace (the cycle checks of pipeline.energy.cycle): 1.5 g,
# beyond any road car's braking or launch; a larger step is a recording defect.
MAX_ACCEL_MPS2 = 15.0
MAX_GAP_S = 5.0
_STEP_REL_TOL = 1e-3


@dataclass(frozen=True)
class Trace:
    """One vehicle's speed trace, uniformly sampled every ``dt_s`` from ``time_s[0]``."""

    scenario_id: str
    vehicle_id: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    dt_s: float
    driver: str = ""


@dataclass(frozen=True)
class TraceReport:
    """What reading a file found and did, printed by the CLI."""

    path: str
    kind: str
    n_vehicles: int
    n_samples: int
    step_s_found: str  # e.g. "0.1" or "0.5..2 (irregular)"
    resampled: int  # vehicles interpolated onto step_s
    speed_max_mps: float

    def line(self) -> str:
        what = f"{self.resampled} resampled to the powertrain step" if self.resampled else "no resampling"
        return (f"{self.path}: {self.kind}, {self.n_vehicles} vehicle(s), {self.n_samples} samples, "
                f"time step {self.step_s_found} s, max speed {self.speed_max_mps:.1f} m/s, {what}")


def resample(time_s: np.ndarray, speed_mps: np.ndarray, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation onto ``time_s[0] + k step_s`` up to the last sample (module rule)."""
    t = np.asarray(time_s, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    n = int(math.floor((t[-1] - t[0]) / step_s + 1e-9)) + 1
    grid = t[0] + np.arange(n) * step_s
    return grid, np.interp(grid, t, v)


def _check_vehicle(path: str, vid: str, t: np.ndarray, v: np.ndarray) -> None:
    who = f"{path}: vehicle '{vid}'"
    if len(t) < 2:
        raise TraceError(f"{who}: {len(t)} sample(s); a trace needs at least 2")
    for name, a in (("time_s", t), ("speed_mps", v)):
        if not np.all(np.isfinite(a)):
            raise TraceError(f"{who}: column '{name}' has NaN or inf values")
    if v.min() < 0:
        raise TraceError(f"{who}: negative speed {v.min():g} m/s in 'speed_mps'")
    if v.max() > MAX_SPEED_MPS:
        raise TraceError(f"{who}: speed {v.max():g} in 'speed_mps' is above {MAX_SPEED_MPS:g} "
                         f"m/s; is the column in km/h or mph? speed_mps must be in m/s")
    d = np.diff(t)
    if (d <= 0).any():
        i = int(np.argmax(d <= 0))
        raise TraceError(f"{who}: 'time_s' does not increase at t={t[i]:g} s")
    if d.max() > MAX_GAP_S:
        i = int(np.argmax(d))
        raise TraceError(f"{who}: gap of {d[i]:g} s at t={t[i]:g} s (more than {MAX_GAP_S:g} s "
                         f"is not interpolated)")


def traces_from_frame(df: pd.DataFrame, path: str, kind: str, step_s: float,
                       default_scenario: str) -> tuple[list[Trace], TraceReport]:
    missing = [c for c in ("time_s", "speed_mps") if c not in df.columns]
    if missing:
        raise TraceError(f"{path}: column '{missing[0]}' is missing; a trace file needs "
                         f"'time_s' and 'speed_mps' (optional 'vehicle_id', 'scenario_id')")
    if "vehicle_id" not in df.columns:
        df = df.assign(vehicle_id="1")
    if "scenario_id" not in df.columns:
        df = df.assign(scenario_id=default_scenario)
    if "driver" not in df.columns:
        df = df.assign(driver="")
    df = df.astype({"vehicle_id": str, "scenario_id": str, "driver": str})
    traces, steps, n_res = [], [], 0
    for (sid, vid), g in df.groupby(["scenario_id", "vehicle_id"], sort=True):
        g = g.sort_values("time_s", kind="stable")
        t = g["time_s"].to_numpy(np.float64)
        v = g["speed_mps"].to_numpy(np.float64)
        _check_vehicle(path, vid, t, v)
        d = np.diff(t)
        steps.append((float(d.min()), float(d.max())))
        if np.abs(d - step_s).max() > _STEP_REL_TOL * step_s:
            t, v = resample(t, v, step_s)
            n_res += 1
        traces.append(Trace(sid, vid, t - t[0], v, step_s, str(g["driver"].iloc[0])))
    if not traces:
        raise TraceError(f"{path}: no samples")
    lo = min(s[0] for s in steps)
    hi = max(s[1] for s in steps)
    found = f"{lo:g}" if abs(hi - lo) <= _STEP_REL_TOL * lo else f"{lo:g}..{hi:g} (irregular)"
    rep = TraceReport(path, kind, len(traces), int(len(df)), found, n_res,
                      float(df["speed_mps"].max()))
    return traces, rep


# FCD attributes read besides id and speed; present in SUMO's default --fcd-output.
_FCD_OPTIONAL = {"acceleration": "accel_mps2", "slope": "slope_deg"}


def _open_text(path: Path):
    return gzip.open(path, "rt", encoding="utf-8") if path.suffix == ".gz" else \
        open(path, encoding="utf-8")


def _fcd_line(path: Path, timestep: int, vehicle: int | None) -> int | None:
    """The line of the ``timestep``-th <timestep> (0-based) or of its ``vehicle``-th <vehicle>:
    only looked up for an error message (sumolib gives no positions)."""
    k_t, k_v = -1, -1
    try:
        with _open_text(path) as f:
            for n, line in enumerate(f, 1):
                k_t += line.count("<timestep")
                if k_t < timestep:
                    continue
                if vehicle is None:
                    return n
                k_v += line.count("<vehicle")
                if k_v >= vehicle:
                    return n
    except (OSError, UnicodeDecodeError, EOFError):
        return None
    return None


def read_fcd(path: str | Path) -> pd.DataFrame:
    """SUMO ``--fcd-output`` XML (plain or ``.gz``) as a table, read with sumolib.

    Columns ``time_s, vehicle_id, speed_mps`` and, where the file has them, ``accel_mps2``
    (FCD ``acceleration``) and ``slope_deg`` (``slope``). Every value is checked: a missing or
    non-numeric ``time`` / ``speed`` / ``acceleration`` / ``slope`` is a ``TraceError`` (exit 2)
    naming the file, the line, the vehicle and the attribute. The energy stage builds the drive
    cycle from the speed (acceleration is its derivative, checked against it by the cycle
    checks of ``pipeline.energy.cycle``); the built-in powertrains drive a flat road, so the
    slope is read and kept but not used."""
    p = Path(path)
    rows_t, rows_id, rows_v = [], [], []
    optional: dict[str, list[float]] = {c: [] for c in _FCD_OPTIONAL.values()}
    present = set()

    def number(raw, what: str, k_t: int, k_v: int | None, vid: str | None) -> float:
        try:
            x = float(raw)
        except (TypeError, ValueError):
            x = math.nan
        if not math.isfinite(x):
            line = _fcd_line(p, k_t, k_v)
            who = f" vehicle '{vid}'" if vid is not None else ""
            got = "missing" if raw is None else f"{raw!r}, not a finite number"
            raise TraceError(f"{p}:{line or '?'}:{who} attribute '{what}' is {got} (SUMO FCD "
                             f"output expected: numbers in SI units)")
        return x

    try:
        for k_t, ts in enumerate(sumolib.xml.parse(str(p), "timestep")):
            t = number(ts.time, "time", k_t, None, None)
            for k_v, v in enumerate(ts.vehicle or []):
                vid = v.id
                if not vid:
                    raise TraceError(f"{p}:{_fcd_line(p, k_t, k_v) or '?'}: a <vehicle> at "
                                     f"time {t:g} has no 'id'")
                rows_t.append(t)
                rows_id.append(vid)
                rows_v.append(number(v.speed, "speed", k_t, k_v, vid))
                for attr, col in _FCD_OPTIONAL.items():
                    raw = getattr(v, attr, None) if v.hasAttribute(attr) else None
                    if raw is not None:
                        present.add(col)
                        optional[col].append(number(raw, attr, k_t, k_v, vid))
                    else:
                        optional[col].append(math.nan)
    except TraceError:
        raise
    except (ET.ParseError, xml.sax.SAXParseException) as exc:
        raise TraceError(f"{p}: not valid XML: {exc}") from None
    except (OSError, EOFError, UnicodeDecodeError) as exc:  # a damaged .gz, a binary file
        raise TraceError(f"{p}: cannot be read as SUMO FCD XML ({type(exc).__name__}: "
                         f"{exc})") from None
    df = pd.DataFrame({"time_s": rows_t, "vehicle_id": rows_id, "speed_mps": rows_v})
    for col in sorted(present):
        df[col] = optional[col]
        missing = df[col].isna()
        if missing.any():
            i = int(np.argmax(missing.to_numpy()))
            attr = next(a for a, c in _FCD_OPTIONAL.items() if c == col)
            raise TraceError(f"{p}: vehicle '{df['vehicle_id'].iat[i]}' at time "
                             f"{df['time_s'].iat[i]:g} has no '{attr}' while other samples "
                             f"have one")
    return df


def _kind(path: Path) -> str:
    if path.is_dir():
        return "dataset"
    suffix = "".join(path.suffixes[-2:]).lower()
    if suffix.endswith(".xml") or suffix.endswith(".xml.gz"):
        return "fcd"
    if suffix.endswith(".parquet"):
        return "parquet"
    if suffix.endswith(".csv"):
        return "csv"
    raise TraceError(f"{path}: unknown trace format; expected a trajectories folder, SUMO FCD "
                     f"XML (.xml), .csv or .parquet")


def read_traces(path: str | Path, step_s: float) -> tuple[list[Trace], TraceReport]:
    """Every vehicle's trace in a file (FCD XML, CSV, Parquet, EPA cycle CSV), on ``step_s``."""
    p = Path(path)
    if not p.exists():
        raise TraceError(f"{p}: file not found")
    kind = _kind(p)
    if kind == "dataset":
        raise TraceError(f"{p}: a trajectories dataset folder; use `pipeline run energy "
                         f"--trajectories` for it")
    if kind == "fcd":
        df, label = read_fcd(p), "SUMO FCD XML"
        if df.empty:
            raise TraceError(f"{p}: no <vehicle> samples in the FCD file")
    elif kind == "parquet":
        df, label = pd.read_parquet(p), "Parquet table"
    else:
        df, label = pd.read_csv(p), "CSV table"
        if {"cycSecs", "cycMps"} <= set(df.columns):
            df = df.rename(columns={"cycSecs": "time_s", "cycMps": "speed_mps"})
            label = "EPA cycle CSV"
    # "fcd.xml.gz" -> scenario "fcd" (a scenario id becomes a folder name: no dots)
    stem = Path(p.stem).stem if p.suffix.lower() == ".gz" else p.stem
    return traces_from_frame(df, str(p), label, step_s, stem)


# ---- into an output folder ---------------------------------------------------------------


def external_rules(wf):
    """Cycle rules for traces from elsewhere: evaluated whole, with the trace checks of
    :mod:`pipeline.energy.cycle` but bounds of any road car, not of our road's traffic."""
    return dataclasses.replace(CycleRules.from_workflow(wf), whole_trace=True,
                               speed_max_mps=MAX_SPEED_MPS, accel_min_mps2=-MAX_ACCEL_MPS2,
                               accel_max_mps2=MAX_ACCEL_MPS2,
                               kinetic_power_max_w_per_kg=KINETIC_POWER_MAX_W_PER_KG)


def route_position_m(speed_mps: np.ndarray, dt_s: float) -> np.ndarray:
    """Distance along the route from speed (trapezoid), from 0."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (speed_mps[1:] + speed_mps[:-1]) * dt_s)])

#: manifest.json field listing the scenarios imported from external traces (evaluated whole).
MANIFEST_KEY = "external_traces"


def _trajectory_table(traces: list[Trace]):
    import pyarrow as pa

    cols: dict[str, list] = {n: [] for n in TRAJECTORY.names}
    for tr in traces:
        n = len(tr.time_s)
        # Distance along the route from speed (trapezoid): FCD lane positions restart per edge.
        pos = route_position_m(tr.speed_mps, tr.dt_s)
        # SUMO's convention (backward difference), which the cycle checks compare against
        acc = np.concatenate([[0.0], np.diff(tr.speed_mps) / tr.dt_s])
        cols["scenario_id"] += [tr.scenario_id] * n
        cols["vehicle_id"] += [tr.vehicle_id] * n
        cols["time_s"] += list(tr.time_s)
        cols["position_m"] += list(pos)
        cols["speed_mps"] += list(tr.speed_mps)
        cols["accel_mps2"] += list(acc)
        cols["driver"] += [tr.driver] * n
        for k in TRAJECTORY.names:
            if k not in ("scenario_id", "vehicle_id", "time_s", "position_m", "speed_mps",
                         "accel_mps2", "driver"):
                cols[k] += [None] * n
    return pa.table(cols, schema=TRAJECTORY)


def import_traces(path: str | Path, out_dir: Path, step_s: float) -> TraceReport:
    """Write the traces of an external file into ``out_dir/trajectories/`` (one partition per
    scenario id) and list them in the manifest, so the energy stage evaluates them whole.

    The caller holds the folder lock. An existing partition of the same scenario id is
    replaced only if it came from an import too (never our own traffic output)."""
    traces, rep = read_traces(path, step_s)
    write_traces(traces, path, out_dir)
    return rep


def write_traces(traces: list[Trace], path: str | Path, out_dir: Path) -> None:
    """The write half of :func:`import_traces` (traces read and checked before the output
    folder is touched, so a bad file leaves nothing behind)."""
    out_dir = Path(out_dir)
    known = set(catalog.read_manifest(out_dir).get(MANIFEST_KEY, []))
    by_sid: dict[str, list[Trace]] = {}
    for tr in traces:
        by_sid.setdefault(tr.scenario_id, []).append(tr)
    for sid in by_sid:
        if catalog.trajectories.partition_path(out_dir, sid).exists() and sid not in known:
            raise TraceError(f"{path}: scenario '{sid}' already exists in {out_dir} as traffic "
                             f"output; choose another --out")
    for sid, group in sorted(by_sid.items()):
        catalog.trajectories.write_partition(out_dir, sid, _trajectory_table(group))
    catalog.update_manifest(out_dir, **{MANIFEST_KEY: sorted(known | set(by_sid))})


def link_dataset(src: Path, out_dir: Path) -> int:
    """Bring another run's trajectories (and scenarios.parquet) into ``out_dir`` (hard links
    where possible, else copies); returns the number of partitions."""
    import os
    import shutil

    src = Path(src)
    root = src if catalog.trajectories.path(src).is_dir() else src.parent
    if not catalog.trajectories.path(root).is_dir():
        raise TraceError(f"{src}: not a trajectories dataset (expected DIR/trajectories/"
                         f"scenario_id=*/)")
    if root.resolve() == Path(out_dir).resolve():
        return len(catalog.trajectories.list_partitions(root))
    sids = catalog.trajectories.list_partitions(root)
    files = [catalog.trajectories.partition_path(root, s) for s in sids]
    if catalog.scenarios.exists(root):
        files.append(catalog.scenarios.path(root))
    for f in files:
        dst = Path(out_dir) / f.relative_to(root)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.exists():
            continue
        try:
            os.link(f, dst)
        except OSError:
            shutil.copy2(f, dst)
    return len(sids)
