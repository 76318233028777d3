"""The study definition: a typed, validated view of a ``workflows/*.toml`` file.

Every section of the TOML maps to a frozen dataclass below; every field declares its type and
allowed range in its metadata. ``load_workflow`` rejects unknown keys, wrong types and
out-of-range values at load time with a message naming the file, the key and what is allowed,
so a bad study never starts. The workflow is assembled
(powertrains, road files, MPC settings) above the domains, in :mod:`pipeline.workflow`. Command-line overrides (``--set section.key=value``) are applied to
the raw TOML before validation, so they obey the same rules.

Defaults follow ``docs/method.md``; where it is silent, the field's comment says why the value.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from pipeline.errors import ConfigError
from pipeline.models import BUILTIN_POWERTRAINS
from pipeline.quantities import STEP_S, VEHICLE_LENGTH_M

MPH_MPS = 0.44704


def _f(default: Any, lo: float | None = None, hi: float | None = None, choices: tuple = (),
       doc: str = "") -> Any:
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc}
    if isinstance(default, list):
        return field(default_factory=lambda d=default: list(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class StudyConfig:
    name: str = _f("study")
    out: str = _f("runs/study", doc="output folder, relative to the current directory; "
                                    "a leading ~ is the home folder")
    flows_vph: list[float] = _f([2000.0], lo=1.0, hi=100_000.0,
                               doc="input flow per lane (at most 4000) on the generated road; "
                                   "on road.network the network's total demand")
    penetrations: list[float] = _f([0.0], lo=0.0, hi=1.0, doc="CAV share of vehicles, 0..1")
    seeds: list[int] = _f([1], lo=0, hi=2**31 - 1)
    duration_s: float = _f(3600.0, lo=10.0, hi=6 * 3600.0,
                           doc="measured time after warm-up (docs/method.md section 5)")
    cav_controllers: list[str] = _f(["mpc"],
                                    doc="CAV controllers to run: mpc (the study's), acc, cacc "
                                        "or a [controllers.<name>] table (your own class)")
    workers: int = _f(0, lo=0, hi=256, doc="parallel scenario processes; 0 = one per core")


@dataclass(frozen=True)
class RoadConfig:
    length_m: float = _f(3650.0, lo=1200.0, hi=50_000.0)
    speed_limit_mps: float = _f(55 * MPH_MPS, lo=5.0, hi=45.0)
    step_s: float = _f(STEP_S, lo=0.01, hi=1.0)
    boundary_m: float = _f(500.0, lo=0.0, hi=5000.0,
                           doc="dropped at each end from every measure (docs/method.md section 5)")
    cell_length_m: float = _f(50.0, lo=5.0, hi=1000.0, doc="space cell for density plots")
    cell_time_s: float = _f(10.0, lo=1.0, hi=600.0, doc="time cell for density plots")
    # A user's SUMO scenario instead of the generated road (pipeline/traffic/network.py). Paths
    # are relative to the current directory (like study.out) and stored resolved.
    network: str = _f("", doc="SUMO .net.xml; empty = the generated single-lane road")
    routes: list[str] = _f([], doc="SUMO route files (vehicles, trips, flows) for road.network")
    measure_edges: list[str] = _f([], doc="control volume; default: each route minus "
                                          "boundary_m at both ends")
    files_sha256: str = _f("", doc="derived at load from the network and route files")


@dataclass(frozen=True)
class VehicleConfig:
    """One acceleration capability for every vehicle (a compact SUV, docs/method.md sections 2 and 3.4)."""

    length_m: float = _f(VEHICLE_LENGTH_M, lo=2.0, hi=20.0, doc="Ford Escape overall length is 4.59 m")
    accel_m1: float = _f(0.285, lo=-5.0, hi=5.0, doc="u <= b1 + m1 v (docs/method.md section 3.4)")
    accel_b1: float = _f(2.00, lo=0.0, hi=10.0)
    accel_m2: float = _f(-0.121, lo=-5.0, hi=5.0, doc="u <= b2 + m2 v (docs/method.md section 3.4)")
    accel_b2: float = _f(4.83, lo=0.0, hi=10.0)
    decel_mps2: float = _f(6.0, lo=1.0, hi=12.0, doc="SUMO comfortable-to-hard braking")
    emergency_decel_mps2: float = _f(9.0, lo=1.0, hi=12.0)

    def accel_profile(self) -> tuple[list[float], list[float]]:
        """Speed-dependent maximum acceleration min(b1 + m1 v, b2 + m2 v) as (speeds, accels)
        breakpoints: SUMO's ``speedTable``/``maxAccelProfile`` (linearly interpolated, so the
        breakpoints at the kink and at the top speed reproduce the two MPC bounds of
        docs/method.md section 3.4 exactly)."""
        v_knee = (self.accel_b2 - self.accel_b1) / (self.accel_m1 - self.accel_m2)
        v_top = -self.accel_b2 / self.accel_m2 if self.accel_m2 < 0 else 60.0
        speeds = [0.0, v_knee, v_top]
        accels = [self.accel_b1, self.accel_b1 + self.accel_m1 * v_knee, 0.01]
        return speeds, accels


@dataclass(frozen=True)
class HumanConfig:
    """Wiedemann 99 drivers (docs/method.md section 4). VISSIM defaults except CC1 (drawn per driver).

    CC1 is the desired time headway; it is drawn per driver from a shifted lognormal fitted to
    car-following headways on US freeways (docs/calibration.md gives the sources). VISSIM's
    defaults: CC0 1.50 m, CC2 4.00 m, CC3 -8 s, CC4 -0.35, CC5 0.35, CC6 11.44, CC7 0.25 m/s^2,
    CC8 3.50 m/s^2, CC9 1.50 m/s^2 (PTV VISSIM manual, driving behaviour, Wiedemann 99).
    """

    desired_speed_below_mps: float = _f(10 * MPH_MPS, lo=0.0, hi=20.0,
                                        doc="desired speeds from limit - this ...")
    desired_speed_above_mps: float = _f(5 * MPH_MPS, lo=0.0, hi=20.0, doc="... to limit + this")
    cc1_shift_s: float = _f(0.8, lo=0.0, hi=3.0,
                            doc="lognormal shift of CC1 = the shortest desired headway; "
                                "not below action_step_s (see _cross_checks)")
    cc1_log_mean: float = _f(-0.5, lo=-5.0, hi=3.0, doc="mu of ln(CC1 - shift)")
    cc1_log_sigma: float = _f(0.45, lo=0.01, hi=3.0, doc="sigma of ln(CC1 - shift)")
    cc1_max_s: float = _f(4.0, lo=0.5, hi=10.0, doc="truncate the long tail (free flow)")
    cc0_m: float = _f(1.5, lo=0.0, hi=10.0)
    cc2_m: float = _f(4.0, lo=0.0, hi=20.0)
    cc3_s: float = _f(-8.0, lo=-30.0, hi=0.0)
    cc4_mps: float = _f(-0.35, lo=-5.0, hi=0.0)
    cc5_mps: float = _f(0.35, lo=0.0, hi=5.0)
    cc6: float = _f(11.44, lo=0.0, hi=30.0)
    cc7_mps2: float = _f(0.25, lo=0.0, hi=5.0)
    cc8_mps2: float = _f(3.5, lo=0.1, hi=10.0)
    cc9_mps2: float = _f(1.5, lo=0.1, hi=10.0)
    # "w99": our compiled Wiedemann 99 as VISSIM defines it, with a per-driver perception
    # delay and a collision-freedom guard (pipeline/traffic/human, docs/calibration.md);
    # "sumo-w99": SUMO's own W99 with action_step_s (the model before issue 18).
    # The default is "w99" since issue 18: with the own-speed share 0.5 and a 0.6-1.0 s
    # perception delay it meets every calibration target on seeds 1-6 (docs/calibration.md,
    # "Result"): 3-4 waves per hour at 2000 veh/h moving upstream at 10-14 km/h, 5.1-6.8 %
    # below the input flow, no braking beyond 6 m/s^2, 0 collisions.
    model: str = _f("w99", choices=("w99", "sumo-w99"),
                    doc="human car-following model: w99 (our VISSIM-style W99 with waves, the "
                        "default; see docs/calibration.md) or sumo-w99 (SUMO's W99, the model "
                        "before issue 18)")
    action_step_s: float = _f(0.8, lo=0.0, hi=3.0,
                              doc="sumo-w99 only: driver reaction (SUMO actionStepLength); "
                                  "0 = every step")
    reaction_min_s: float = _f(0.6, lo=0.0, hi=3.0,
                               doc="w99: perception delay drawn per driver, uniform from this")
    reaction_max_s: float = _f(1.0, lo=0.0, hi=3.0, doc="... to this")
    start_reaction_min_s: float = _f(0.9, lo=0.0, hi=5.0,
                                     doc="w99: start-up delay of a stopped driver, uniform "
                                         "per driver from this")
    start_reaction_max_s: float = _f(1.5, lo=0.0, hi=5.0, doc="... to this")
    stand_speed_mps: float = _f(1.0, lo=0.0, hi=10.0,
                                doc="w99: a driver slower than this stands: it creeps at most "
                                    "this fast until it starts (start_rule leader), or sees "
                                    "with its start-up delay (speed)")
    start_speed_mps: float = _f(1.5, lo=0.0, hi=10.0,
                                doc="w99 (start_rule leader): a leader faster than this has "
                                    "departed")
    # "leader": a standing driver moves off its start-up delay after its leader departed
    # (slow-to-start); "speed": below stand_speed_mps the start-up delay replaces the
    # perception delay (the first version; docs/calibration.md "The jam's shape").
    start_rule: str = _f("leader", choices=("leader", "speed"),
                         doc="w99: start-up delay counted from the leader's departure "
                             "(leader) or used as the perception delay of a standing driver "
                             "(speed, the first version)")
    # 1.0: the driver sees its own speed as late as the gap and its leader (the model before
    # the calibration); < 1: earlier; 0.5 is the calibrated default (docs/calibration.md). The
    # split is a modelling choice: Treiber, Kesting & Helbing (2006) separate reaction time
    # from estimation errors, and the own speed (vestibular, optical flow) is not the same
    # stimulus as the leader's gap (docs/calibration.md).
    own_speed_delay_share: float = _f(0.5, lo=0.0, hi=1.0,
                                      doc="w99: the own speed is seen this share of the "
                                          "perception delay late (1 = as late as the gap, "
                                          "0 = at once)")
    anticipation: bool = _f(False, doc="w99: drivers extrapolate what they perceived over "
                                       "their delay (Treiber, Kesting, Helbing 2006)")
    # Regime f (following): "cc7" = the oscillation acceleration +-CC7 towards the leader's
    # speed (VISSIM manual: CC7 is "the actual acceleration during the oscillation process");
    # "hold" = keep the previous acceleration, at least CC7 (w99-demo, SUMO). With a perception
    # delay, "hold" latches the braking of regime B and the free acceleration of regime w into
    # ordinary following and doubles the humans' acceleration activity (docs/calibration.md).
    following: str = _f("cc7", choices=("hold", "cc7"),
                        doc="w99 regime f: +-CC7 towards the leader's speed (cc7, VISSIM's "
                            "oscillation acceleration) or hold the previous acceleration "
                            "(hold: w99-demo, SUMO)")
    guard_margin_m: float = _f(0.5, lo=0.0, hi=5.0,
                               doc="w99: gap the collision guard keeps if leader and follower "
                                   "both brake at vehicle.emergency_decel_mps2")
    free_gap_m: float = _f(250.0, lo=10.0, hi=2000.0,
                           doc="w99: a leader further away than this is not followed")


@dataclass(frozen=True)
class CavConfig:
    max_speed_mps: float = _f(55 * MPH_MPS, lo=5.0, hi=45.0,
                              doc="CAV desired (max) speed; tuned per scenario when "
                                  "normalisation is on")
    acc_tau_s: float = _f(1.4, lo=0.1, hi=5.0, doc="SUMO ACC time gap (baseline controller)")
    cacc_tau_s: float = _f(0.6, lo=0.1, hi=5.0, doc="SUMO CACC time gap (baseline controller)")


@dataclass(frozen=True)
class EnergyConfig:
    powertrains: list[str] = _f(list(BUILTIN_POWERTRAINS),
                                doc="built-in cv, ev, hev or any [powertrains.<name>] table "
                                    "(pipeline/energy/powertrains.py)")
    ramp_accel_mps2: float = _f(1.5, lo=0.1, hi=5.0,
                                doc="warm-up ramp 0 -> first speed, excluded from results")
    min_duration_s: float = _f(20.0, lo=1.0, hi=3600.0,
                               doc="shorter traces get status 'failed: too short'")
    vehicles_per_task: int = _f(400, lo=1, hi=100_000, doc="vehicles per dask task")
    # 'ok' means the powertrain followed the trace: a row whose largest speed shortfall or
    # overshoot (after the warm-up ramp) exceeds this is 'failed: trace not followed'. 0.25 m/s
    # is issue 9's default: the EPA cycles are followed within 0.011 m/s where the vehicles can
    # (vehicle_models/*/reference_results.csv), while the US EPA's dynamometer drive-trace
    # tolerance is +-2 mph (0.9 m/s) within +-1 s (40 CFR 86.115-78(b)): 0.25 m/s at every
    # 0.1 s sample is a strict but reachable rule.
    max_trace_error_mps: float = _f(0.25, lo=0.01, hi=5.0,
                                    doc="larger model trace errors fail the row")
    # A declared FMU's time limit per vehicle (pipeline/energy/modelhost.py): past it the row is
    # 'failed: <pt> model timeout'. 300 s is far above any honest model: our FMUs take 14-43 ms
    # for a 300 s trace (docs/field-notes.md), a 1 h trace about 0.5 s.
    model_timeout_s: float = _f(300.0, lo=0.1, hi=86400.0,
                                doc="per-vehicle time limit of a declared FMU")


@dataclass(frozen=True)
class ReportConfig:
    # SUMO's HBEFA4 / MMPEVEM models on the stored traces, beside our CV / EV (report table 16,
    # pipeline/report/sumo_emissions.py). On the default study it took 91 s for 1521 vehicles
    # on a shared machine, about twice the energy stage; stored and reused on reruns.
    sumo_emissions: bool = _f(True, doc="evaluate SUMO's emission models as a reference")


@dataclass(frozen=True)
class NormalisationConfig:
    enabled: bool = _f(False)
    tolerance: float = _f(0.02, lo=0.001, hi=0.5, doc="|travel-time change| target (docs/method.md section 5)")
    max_iterations: int = _f(6, lo=1, hi=30)
    speed_min_mps: float = _f(15.0, lo=1.0, hi=45.0)
    speed_max_mps: float = _f(33.0, lo=1.0, hi=45.0)
    # From this CAV share on, the search starts at the knee (the all-human reference's space-mean
    # speed) instead of the default speed: there the CAVs set the platoon speeds. Measured on
    # the paper's grid (600 s, 500 / 1250 / 2000 veh/h, MPC / ACC / CACC): at >= 50 % CAVs the
    # knee was within +-2 % at 51 of the 54 points (pipeline/study.py has the search).
    knee_first_penetration: float = _f(0.5, lo=0.0, hi=1.0,
                                       doc="CAV share from which the search starts at the knee")


@dataclass(frozen=True)
class Workflow:
    study: StudyConfig = field(default_factory=StudyConfig)
    road: RoadConfig = field(default_factory=RoadConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    humans: HumanConfig = field(default_factory=HumanConfig)
    cav: CavConfig = field(default_factory=CavConfig)
    mpc: dict = field(default_factory=dict)  # raw [mpc]; typed by MPCSettings.from_workflow at load
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    normalisation: NormalisationConfig = field(default_factory=NormalisationConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
    # energy.powertrains resolved to specs (built-ins and [powertrains.*] tables, FMUs checked)
    powertrains: dict = field(default_factory=dict)
    # [controllers.<name>] tables: your own CAV controller classes (pipeline/control/plugin.py)
    controllers: dict = field(default_factory=dict)
    source: str = "<defaults>"

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("source")
        # JSON-native (tuples -> lists), so a manifest read back compares equal.
        d["powertrains"] = json.loads(json.dumps(d["powertrains"]))
        for spec in d["powertrains"].values():
            spec.pop("source", None)  # where it was declared: no number depends on it
            if spec.get("builtin"):
                # fmus/<name>.fmu of this checkout; its contents are fingerprinted by hash
                # (provenance ``fmus``), so a moved checkout does not make results stale
                spec.pop("fmu", None)
        # A declared controller the grid does not run changes no number.
        d["controllers"] = {k: v for k, v in d["controllers"].items()
                            if k in self.study.cav_controllers}
        return d


_SECTIONS = {
    "study": StudyConfig, "road": RoadConfig, "vehicle": VehicleConfig, "humans": HumanConfig,
    "cav": CavConfig, "energy": EnergyConfig, "normalisation": NormalisationConfig,
    "report": ReportConfig,
}


def _rule(f: dataclasses.Field, typ: Any) -> str:
    m = f.metadata
    parts = [getattr(typ, "__name__", str(typ))]
    if m.get("choices"):
        parts.append("one of " + ", ".join(map(repr, m["choices"])))
    if m.get("lo") is not None or m.get("hi") is not None:
        parts.append(f"in [{m.get('lo')}, {m.get('hi')}]")
    return " ".join(parts)


def _check_scalar(value: Any, typ: type, f: dataclasses.Field, where: str, full: str) -> Any:
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: '{full}' must be true or false, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: '{full}' must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: '{full}' must be finite, got {value!r}")
    elif typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: '{full}' must be an integer, got {value!r}")
    elif typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: '{full}' must be a string, got {value!r}")
    m = f.metadata
    if m.get("choices") and value not in m["choices"]:
        raise ConfigError(f"{where}: '{full}' = {value!r} is not allowed; "
                          f"expected one of {', '.join(map(repr, m['choices']))}")
    lo, hi = m.get("lo"), m.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{where}: '{full}' = {value!r} is out of range; "
                          f"allowed {_rule(f, typ)}")
    return value


def _build_section(cls: type, raw: dict, where: str, section: str) -> Any:
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: [{section}] must be a table")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key '{section}.{unknown[0]}'; "
                          f"allowed keys in [{section}]: {', '.join(fields)}")
    values = {}
    for name, value in raw.items():
        f, typ, full = fields[name], hints[name], f"{section}.{name}"
        if get_origin(typ) is list:
            (item,) = get_args(typ)
            if not isinstance(value, list) or not value:
                raise ConfigError(f"{where}: '{full}' must be a non-empty list of "
                                  f"{_rule(f, item)}, got {value!r}")
            values[name] = [_check_scalar(v, item, f, where, full) for v in value]
            if len(set(values[name])) != len(values[name]):
                raise ConfigError(f"{where}: '{full}' has duplicate entries: {value!r}")
        else:
            values[name] = _check_scalar(value, typ, f, where, full)
    return cls(**values)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``section.key=value`` where value is TOML (``[500, 1000]``, ``true``, ``"x"``).

    A bare word that is not valid TOML is taken as a string, so ``--set study.name=demo`` works.
    """
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"override '{text}': expected section.key=value")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip().split("."), value


def read_workflow(path: str | Path | None, overrides: list[str] = ()
                  ) -> tuple[dict[str, Any], dict, dict, str]:
    """Read, override and validate one workflow file: (sections as records, raw ``[mpc]``
    table, raw TOML, where). Raises ``ConfigError`` naming file and key. The workflow is
    assembled from it (powertrains resolved, road files checked, MPC settings derived) by
    :func:`pipeline.workflow.load_workflow`."""
    where = str(path) if path else "<defaults>"
    raw: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if p.is_dir():
            raise ConfigError(f"{where}: is a folder; --workflow expects a TOML file "
                              f"(e.g. workflows/smoke.toml)")
        if not p.is_file():
            raise ConfigError(f"{where}: workflow file not found")
        try:
            raw = tomllib.loads(p.read_text(encoding="utf-8"))
        except UnicodeDecodeError as e:
            raise ConfigError(f"{where}: not a UTF-8 text file (byte {e.start}); a workflow "
                              f"is a TOML file") from None
        except OSError as e:
            raise ConfigError(f"{where}: cannot read the workflow file ({e.strerror})") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{where}: not valid TOML: {e}") from None
    for text in overrides:
        keys, value = parse_override(text)
        node = raw
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override '{text}': '{k}' is not a table")
        node[keys[-1]] = value
        where = f"{where} (with --set overrides)" if "--set" not in where else where

    allowed = set(_SECTIONS) | {"mpc", "powertrains", "controllers"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown section [{unknown[0]}]; "
                          f"allowed sections: {', '.join(sorted(allowed))}")
    sections = {name: _build_section(cls, raw.get(name, {}), where, name)
                for name, cls in _SECTIONS.items()}
    mpc = raw.get("mpc", {})
    if not isinstance(mpc, dict):
        raise ConfigError(f"{where}: [mpc] must be a table")
    return sections, mpc, raw, where


def cross_checks(wf: Workflow, where: str) -> None:
    """Checks across sections of one workflow (the MPC's are ``MPCSettings.from_workflow``'s)."""
    r, h = wf.road, wf.humans
    if not r.network and max(wf.study.flows_vph) > 4000.0:
        raise ConfigError(f"{where}: 'study.flows_vph' = {max(wf.study.flows_vph)!r} is out of "
                          f"range on the single-lane road; allowed float in [1.0, 4000.0]")
    if not r.network and 2 * r.boundary_m >= r.length_m:
        raise ConfigError(f"{where}: 'road.boundary_m' = {r.boundary_m} leaves no control "
                          f"volume on a {r.length_m} m road; must be < road.length_m / 2")
    if h.desired_speed_below_mps >= r.speed_limit_mps:
        raise ConfigError(f"{where}: 'humans.desired_speed_below_mps' must be below "
                          f"road.speed_limit_mps ({r.speed_limit_mps})")
    if h.action_step_s and abs(h.action_step_s / r.step_s - round(h.action_step_s / r.step_s)) > 1e-9:
        raise ConfigError(f"{where}: 'humans.action_step_s' = {h.action_step_s} must be a "
                          f"multiple of road.step_s ({r.step_s})")
    if h.reaction_min_s > h.reaction_max_s:
        raise ConfigError(f"{where}: 'humans.reaction_min_s' = {h.reaction_min_s} is above "
                          f"humans.reaction_max_s = {h.reaction_max_s}")
    if h.model == "sumo-w99" and h.action_step_s > h.cc1_shift_s + 1e-9:
        # A driver who commits to an acceleration for action_step_s but wants to follow at a
        # shorter time headway cannot avoid hitting a leader that brakes hard: kinematics,
        # not behaviour. Found as W99 rear-end collisions in mixed runs at 2000 veh/h.
        raise ConfigError(f"{where}: 'humans.cc1_shift_s' = {h.cc1_shift_s} is below "
                          f"humans.action_step_s = {h.action_step_s}; the shortest desired "
                          f"headway must be at least the reaction interval")
    _check_unique_ids(wf, where)
    n = wf.normalisation
    if n.speed_min_mps >= n.speed_max_mps:
        raise ConfigError(f"{where}: 'normalisation.speed_min_mps' must be < speed_max_mps")


def _check_unique_ids(wf: Workflow, where: str) -> None:
    """Scenario ids carry the flow in whole veh/h and the penetration in whole percent (see
    ``pipeline.traffic.scenario.Scenario.scenario_id``); two grid values that round to the same
    id would share one partition and one of them would silently vanish, so they are refused."""
    for key, values, tag in (("study.flows_vph", wf.study.flows_vph,
                              lambda f: f"{f:04.0f}"),
                             ("study.penetrations", wf.study.penetrations,
                              lambda p: f"{round(p * 100):03d}")):
        seen: dict[str, float] = {}
        for v in values:
            t = tag(v)
            if t in seen:
                unit = "veh/h" if key.endswith("vph") else "percentage point"
                raise ConfigError(f"{where}: '{key}' has {seen[t]!r} and {v!r}, which give the "
                                  f"same scenario id; values must differ by at least 1 {unit} "
                                  f"after rounding")
            seen[t] = v
