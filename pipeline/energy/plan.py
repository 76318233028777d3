"""The driver side of the energy stage before any task runs: what to evaluate, with which
fingerprints, powertrains, rules and chunks; and the check that every input is there.

See :mod:`pipeline.energy.stage` for the rules.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from pipeline import catalog, store
from pipeline.progress import LOG
from pipeline.energy.aggregate import read_scenarios
from pipeline.energy.powertrains import builtin_specs, check_spec
from pipeline.energy.sources import MANIFEST_KEY, external_rules
from pipeline.fmus.build import ensure_built, stored_hash
from pipeline.energy import status as st
from pipeline.energy.cycle import CycleRules
from pipeline.errors import CorruptPartitionError, ExitCode, StaleError
from pipeline.paths import FMU_DIR
from pipeline.provenance import Fingerprint, code_version, config_keys, describe_change, file_sha256


# ---- driver side -------------------------------------------------------------------------

@dataclass(frozen=True)
class _Chunk:
    vehicle_ids: tuple[str, ...]
    time_window_s: tuple[float, float]


def plan_chunks(out_dir: Path, scenario_id: str, per_task: int) -> tuple[list[_Chunk], int]:
    """Cut a scenario's vehicles, in order of appearance, into chunks; also count vehicles.

    Reads only the vehicle id and time columns. Consecutive arrivals share a time window, so
    each chunk's window covers a small part of the partition.
    """
    path = catalog.trajectories.partition_path(out_dir, scenario_id)
    t = store.read_table(path, columns=["vehicle_id", "time_s"], read_dictionary=["vehicle_id"])
    t = t.unify_dictionaries().combine_chunks()
    if t.num_rows == 0:
        return [], 0
    vid = t.column("vehicle_id").chunk(0)
    if vid.null_count:  # rows that belong to no vehicle cannot be given a status: say so
        LOG.warning(f"energy: warning: {scenario_id}: {vid.null_count} trajectory rows without "
                    f"a vehicle_id are ignored")
    times = t.column("time_s")
    # A NaN time would fall outside any window filter and hide the defect from validation.
    windowed = times.null_count == 0 and not pc.any(pc.is_nan(times)).as_py()
    codes = vid.indices.fill_null(-1).to_numpy()
    t_all = times.to_numpy(zero_copy_only=False)
    keep = codes >= 0
    codes, t_all = codes[keep], t_all[keep]
    # Each vehicle's first and last time, NaN-skipping like pandas' groupby min/max (fmin/fmax
    # from NaN: a vehicle whose times are all NaN keeps NaN), in one unbuffered pass each.
    n_codes = len(vid.dictionary)
    t_min = np.full(n_codes, np.nan)
    t_max = np.full(n_codes, np.nan)
    np.fmin.at(t_min, codes, t_all)
    np.fmax.at(t_max, codes, t_all)
    present = np.flatnonzero(np.bincount(codes, minlength=n_codes) > 0)
    names = vid.dictionary.to_pylist()
    ids = [names[c] for c in present]
    t_min, t_max = t_min[present], t_max[present]
    order = sorted(range(len(ids)), key=lambda i: (t_min[i], ids[i]))
    chunks = []
    for k in range(0, len(order), per_task):
        part = order[k:k + per_task]
        window = (float(t_min[part].min()), float(t_max[part].max())) if windowed \
            else (-math.inf, math.inf)
        chunks.append(_Chunk(tuple(ids[i] for i in part), window))
    return chunks, len(ids)


def default_fmu_paths(powertrains: list[str]) -> dict[str, Path]:
    built = ensure_built(FMU_DIR)
    missing = [p for p in powertrains if p not in built]
    if missing:
        raise FileNotFoundError(f"no FMU built for powertrain(s) {missing}; built: {sorted(built)}")
    return {p: Path(built[p]) for p in powertrains}


def plan_powertrains(wf, powertrains: list[str], fmu_paths: dict[str, Path] | None):
    """(powertrain, FMU path) pairs in output order, the specs run step by step, and the
    declared (not built-in) powertrains.

    Built-in powertrains (and any FMU that declares our whole-cycle interface) use the
    whole-cycle runner; every other declared FMU runs through ``generic_fmu``.
    """
    specs = {**builtin_specs(), **getattr(wf, "powertrains", {})}
    builtin = [p for p in powertrains if specs[p].builtin and not (fmu_paths and p in fmu_paths)]
    paths = dict(fmu_paths or {})
    if builtin:
        paths.update(default_fmu_paths(builtin))
    generic = []
    for p in powertrains:
        if p in paths:
            continue
        spec = specs[p]
        paths[p] = Path(spec.fmu)
        if not check_spec(spec).whole_cycle:
            generic.append((p, spec))
    declared = tuple(p for p in powertrains if not specs[p].builtin)
    return tuple((p, str(Path(paths[p]).resolve())) for p in powertrains), tuple(generic), declared


def _rules_by_scenario(wf, out_dir: Path, scenario_ids: list[str]) -> dict[str, CycleRules]:
    info = read_scenarios(out_dir)
    external = set(catalog.read_manifest(out_dir).get(MANIFEST_KEY, []))
    rules = {}
    unknown = []
    for sid in scenario_ids:
        row = info.get(sid)
        if sid in external:  # imported traces: evaluated whole (pipeline.energy.sources)
            rules[sid] = external_rules(wf)
        elif row is None:
            unknown.append(sid)
            rules[sid] = CycleRules.from_workflow(wf)
        else:
            rules[sid] = CycleRules.from_workflow(wf, row.get("warmup_end_s"),
                                                  row.get("duration_s"))
    if unknown:
        LOG.warning(f"energy: warning: no scenarios.parquet row for {len(unknown)} scenario(s) "
                    f"(e.g. {unknown[0]}): warm-up and window rules are off for them")
    return rules


_RETRYABLE = {r.label for r in (st.Reason.MODEL_ERROR, st.Reason.MODEL_NON_FINITE,
                                 st.Reason.MODEL_TIMEOUT)}


def is_retryable(reason: str | None) -> bool:
    """Whether a row's ``reason`` is a runtime or model failure that a rerun retries.

    The rule: an exception inside the model (``model error``), non-finite model output
    (``model returned non-finite``) or a model timeout may not happen again (a worker out of
    memory, an FMU since rebuilt), so a partition holding such rows is not done and is
    evaluated again by the next run. Failures that follow from the input data (a bad
    trajectory, too short, trace not followed) are deterministic: kept, not retried."""
    return reason in _RETRYABLE


def _current_layout(path: Path, rerun_stale: bool) -> bool:
    """Whether an energy partition is in this version's layout; an older one is refused
    (``StaleError`` naming it), or recomputed with ``--rerun-stale`` (False)."""
    try:
        catalog.energy.check_format(path)
    except StaleError:
        if rerun_stale:
            return False
        raise
    return True


def _fmu_hashes(fmu_pairs) -> dict[str, str]:
    return {p: stored_hash(Path(path)) or file_sha256(Path(path)) for p, path in fmu_pairs}


def fingerprint(wf, rules: CycleRules, traj_digest: str, fmus: dict[str, str],
                runner: str) -> Fingerprint:
    """What determines one scenario's energy partition."""
    return Fingerprint(catalog.energy.name, config={**config_keys(wf, "energy"), "runner": runner},
                       scenario=dataclasses.asdict(rules), code=code_version("energy"),
                       fmus=fmus, inputs={catalog.trajectories.name: traj_digest})


def _input_digest(out_dir: Path, sid: str, shared: Fingerprint,
                  seen: dict[str, Fingerprint] | None = None) -> str:
    """The trajectory partition's fingerprint digest (a file's SHA-256 if it has none: written
    by another tool); ``StaleError`` if it was made under other traffic settings."""
    path = catalog.trajectories.partition_path(out_dir, sid)
    try:
        fp = store.read_fingerprint(path)
    except CorruptPartitionError as e:
        raise store.MissingPartitionError(
            f"{path}: corrupt Parquet file ({e.args[1]}); moved to {e.args[2]}; {RECOMPUTE_HINT} "
            f"to recompute it, then the energy stage", ExitCode.CORRUPT) from None
    if fp is not None and seen is not None:
        seen[sid] = fp
    if fp is None:
        return file_sha256(path)
    if fp.shared() != shared:
        raise StaleError(f"{out_dir}: trajectories (e.g. {sid}) were made with "
                         f"{describe_change(fp.shared(), shared)}; rerun the traffic stage "
                         f"(`pipeline run traffic` or `run study`) with --rerun-stale to "
                         f"recompute them, or choose a new --out")
    return fp.digest


def plan(wf, out_dir: Path, scenario_ids: list[str], fmu_pairs, runner: str,
         rerun_stale: bool = False):
    """Which scenarios to evaluate, before anything is written; ``StaleError`` when an energy
    partition was made under other settings (unless ``rerun_stale``) or its trajectories were.

    Returns (scenario ids to evaluate, the fingerprint each partition must have, the cycle
    rules, the trajectories' stored fingerprints)."""
    shared = catalog.trajectories_shared(wf)
    rules = _rules_by_scenario(wf, out_dir, scenario_ids)
    fmus = _fmu_hashes(fmu_pairs)
    upstream: dict[str, Fingerprint] = {}
    want = {sid: fingerprint(wf, rules[sid], _input_digest(out_dir, sid, shared, upstream),
                             fmus, runner)
            for sid in scenario_ids}
    orphans = sorted(set(catalog.energy.list_partitions(out_dir)) - set(scenario_ids))
    if orphans:
        raise StaleError(f"{out_dir}: energy/scenario_id={orphans[0]} (and "
                         f"{len(orphans) - 1} more) has no trajectory partition; rerun the "
                         f"traffic stage, move it out of the folder, or choose a new --out")
    todo, stale, retry = [], [], 0
    for sid in scenario_ids:
        path = catalog.energy.partition_path(out_dir, sid)
        if not path.exists():
            todo.append(sid)
            continue
        try:
            have = store.read_fingerprint(path)
        except CorruptPartitionError as e:
            LOG.warning(f"energy: warning: {e}")
            todo.append(sid)
            continue
        if have != want[sid]:
            stale.append((sid, have))
        elif not _current_layout(path, rerun_stale):
            todo.append(sid)
        elif any(map(is_retryable, store.read_table(path, columns=["reason"])
                     .column("reason").to_pylist())):
            todo.append(sid)
            retry += 1
    if stale and not rerun_stale:
        sid, have = stale[0]
        why = (f"were made with {describe_change(have, want[sid])}" if have is not None
               else "were made without a fingerprint (another version or tool)")
        raise StaleError(f"{out_dir}: energy partitions (e.g. {sid}) {why}; rerun with "
                         f"--rerun-stale to recompute the {len(stale)} stale partition(s), "
                         f"or choose a new --out")
    if retry:
        # a warning: shown with -q too (earlier rows of this folder had failed)
        LOG.warning(f"energy: {retry} scenario(s) with model/runtime failures are evaluated "
                    f"again")
    return sorted(todo + [sid for sid, _ in stale]), want, rules, upstream


RECOMPUTE_HINT = "run the traffic stage (`pipeline run traffic` or `run study`, same workflow)"


def check_inputs(out_dir: Path, present: list[str]) -> None:
    """Every trajectory partition the folder records (manifest entries, scenario rows) must be
    there, whole and unchanged, before any scenario counts as done: a quarantined or deleted
    partition is named with the stage that recomputes it (CORRUPT / STALE), never skipped."""
    m = catalog.read_manifest(out_dir)
    recorded = {k.split("=", 1)[1] for k in m.get("partitions", {})
                if k.startswith("trajectories/scenario_id=")}
    recorded |= {p.stem for p in catalog.scenario_rows.path(out_dir).glob("*.parquet")}
    missing = sorted(recorded - set(present))
    if missing:
        sid = missing[0]
        rel = f"trajectories/scenario_id={sid}/{store.PART_NAME}"
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        moved = store.quarantined(out_dir, rel)
        if moved:
            raise store.MissingPartitionError(
                f"{out_dir / rel}{more}: damaged and moved to {moved[-1]}; {RECOMPUTE_HINT} to "
                f"recompute it, then the energy stage", ExitCode.CORRUPT)
        raise store.MissingPartitionError(
            f"{out_dir / rel}{more}: missing (recorded in the folder, not on disk); "
            f"{RECOMPUTE_HINT} to recompute it, then the energy stage", ExitCode.STALE)
    for sid in present:
        path = catalog.trajectories.partition_path(out_dir, sid)
        try:
            if store.read_fingerprint(path) is None:
                continue  # another tool's file: its bytes are its fingerprint (_input_digest)
        except CorruptPartitionError:
            continue  # named, with its quarantine, by plan()
        try:
            catalog.check_content(out_dir, path, RECOMPUTE_HINT, m)
        except store.MissingPartitionError:
            why = store.verify_file(path)
            if why is None:
                raise  # readable, other bytes: edited in place
            err = store.corrupt(path, why, out_dir)  # damaged: moved aside, recomputed
            raise store.MissingPartitionError(
                f"{path}: corrupt Parquet file ({why}); moved to {err.args[2]}; {RECOMPUTE_HINT} "
                f"to recompute it, then the energy stage", ExitCode.CORRUPT) from None
