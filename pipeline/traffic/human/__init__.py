"""Human drivers driven by our own compiled step (``humans.model = "w99"``, the default).

``human_w99.c`` is Wiedemann 99 as VISSIM defines it, each driver perceiving the situation
``reaction_s`` late (drawn per driver), with a collision-freedom guard; docs/calibration.md
explains every element and its source. SUMO still inserts the vehicles (under each driver's own
W99 vType, so insertion is unchanged) and changes their lanes; from the step after insertion
their speed mode is 0 and the loop applies this model's acceleration exactly, as for MPC CAVs.

The library is built with the system C compiler on first use and cached by a hash of the
source, the compiler and its flags (``$PIPELINE_HUMAN_BUILD_DIR``, else
``~/.cache/cav-energy-pipeline/human-native``): outside the package, because pipeline/traffic
is hashed into the traffic stage's code fingerprint.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import uuid
from ctypes import POINTER, c_double, c_int32, c_void_p
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "human_w99.c"
BUILD_ROOT = Path(os.environ.get("PIPELINE_HUMAN_BUILD_DIR") or
                  Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
                  / "cav-energy-pipeline" / "human-native")
# No fused multiply-add and no fast-math: results do not depend on the CPU's FMA units.
CFLAGS = ["-O2", "-fPIC", "-ffp-contract=off", "-fno-fast-math"]

# Regime codes written by human_step (human_w99.c).
REGIMES = ("free", "A_too_close", "B_approach", "f_following", "w_free")


class HumanBuildError(RuntimeError):
    pass


class _Params(ctypes.Structure):
    _fields_ = [(n, c_double) for n in (
        "cc0", "cc2", "cc3", "cc4", "cc5", "cc6", "cc7", "cc8", "cc9", "dt_s", "decel_mps2",
        "emergency_mps2", "guard_margin_m", "accel_b1", "accel_m1", "accel_b2", "accel_m2",
        "free_gap_m", "stand_speed_mps", "start_speed_mps", "own_speed_share")] + [
            ("hist", c_int32), ("anticipate", c_int32), ("follow_hold", c_int32),
            ("start_hold", c_int32)]


_LIB: dict[str, ctypes.CDLL] = {}


def library_path() -> Path:
    """The compiled library (built if not cached). Raises HumanBuildError."""
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise HumanBuildError(f"no C compiler: '{cc}' not found (set CC, or use "
                              f"humans.model = \"sumo-w99\")")
    h = hashlib.sha256(SOURCE.read_bytes())
    h.update(" ".join([cc, *CFLAGS]).encode())
    final = BUILD_ROOT / f"human-{h.hexdigest()[:20]}.so"
    if final.exists():
        return final
    try:
        BUILD_ROOT.mkdir(parents=True, exist_ok=True)
        tmp = BUILD_ROOT / f".human-{uuid.uuid4().hex}.so"
        res = subprocess.run([cc, *CFLAGS, "-shared", str(SOURCE), "-o", str(tmp), "-lm"],
                             capture_output=True, text=True)
        if res.returncode != 0:
            raise HumanBuildError(f"building {SOURCE.name} failed: {res.stderr[-800:]}")
        os.replace(tmp, final)  # atomic: concurrent scenario processes never see half a file
    except OSError as exc:
        raise HumanBuildError(f"cannot build in {BUILD_ROOT}: {exc} "
                              f"(set PIPELINE_HUMAN_BUILD_DIR)") from exc
    return final


def _lib() -> ctypes.CDLL:
    path = str(library_path())
    lib = _LIB.get(path)
    if lib is None:
        lib = ctypes.CDLL(path)
        lib.human_step.restype = ctypes.c_int
        lib.human_step.argtypes = [POINTER(_Params), c_int32] + [c_void_p] * 18
        _LIB[path] = lib
    return lib


@dataclass(frozen=True)
class HumanModel:
    """The physical parameters of the step (one source: the workflow, see ``from_workflow``)."""

    cc0_m: float
    cc2_m: float
    cc3_s: float
    cc4_mps: float
    cc5_mps: float
    cc6: float
    cc7_mps2: float
    cc8_mps2: float
    cc9_mps2: float
    dt_s: float
    decel_mps2: float
    emergency_mps2: float
    guard_margin_m: float
    accel_b1: float
    accel_m1: float
    accel_b2: float
    accel_m2: float
    free_gap_m: float
    stand_speed_mps: float
    start_speed_mps: float
    max_delay_steps: int
    anticipate: bool
    following: str = "hold"
    start_rule: str = "leader"
    own_speed_delay_share: float = 1.0

    @classmethod
    def from_workflow(cls, wf) -> "HumanModel":
        h, v = wf.humans, wf.vehicle
        return cls(h.cc0_m, h.cc2_m, h.cc3_s, h.cc4_mps, h.cc5_mps, h.cc6, h.cc7_mps2,
                   h.cc8_mps2, h.cc9_mps2, wf.road.step_s, v.decel_mps2,
                   v.emergency_decel_mps2, h.guard_margin_m, v.accel_b1, v.accel_m1,
                   v.accel_b2, v.accel_m2, h.free_gap_m,
                   h.stand_speed_mps, h.start_speed_mps,
                   int(round(max(h.reaction_max_s, h.start_reaction_max_s) / wf.road.step_s)),
                   h.anticipation, h.following, h.start_rule, h.own_speed_delay_share)


class HumanDrivers:
    """Per-driver state of every vehicle of a run (indexed like the demand) and the step call."""

    def __init__(self, model: HumanModel, cc1_s: np.ndarray, desired_mps: np.ndarray,
                 reaction_s: np.ndarray, start_reaction_s: np.ndarray) -> None:
        n = len(cc1_s)
        self.model = model
        self.hist = model.max_delay_steps + 2
        p = model
        self._p = _Params(p.cc0_m, p.cc2_m, p.cc3_s, p.cc4_mps, p.cc5_mps, p.cc6, p.cc7_mps2,
                          p.cc8_mps2, p.cc9_mps2, p.dt_s, p.decel_mps2, p.emergency_mps2,
                          p.guard_margin_m, p.accel_b1, p.accel_m1, p.accel_b2, p.accel_m2,
                          p.free_gap_m, p.stand_speed_mps, p.start_speed_mps,
                          p.own_speed_delay_share, self.hist,
                          int(p.anticipate), int(p.following == "hold"),
                          int(p.start_rule == "leader"))
        self.cc1 = np.ascontiguousarray(np.nan_to_num(cc1_s, nan=0.9), dtype=np.float64)
        self.vdes = np.ascontiguousarray(desired_mps, dtype=np.float64)
        self.delay = np.ascontiguousarray(np.round(np.nan_to_num(reaction_s) / p.dt_s),
                                          dtype=np.int32)
        self.start_delay = np.ascontiguousarray(
            np.round(np.nan_to_num(start_reaction_s) / p.dt_s), dtype=np.int32)
        self.ring = np.zeros(n * self.hist * 5, np.float64)
        self.count = np.zeros(n, np.int32)
        self.a_old = np.zeros(n, np.float64)
        # start_rule "leader": -1 moving; >= 0 standing (steps its leader has been gone);
        # -2 started, not yet faster than stand_speed_mps
        self.stand = np.full(n, -1, np.int32)
        self._lib = _lib()
        self._state = [a.ctypes.data for a in (self.cc1, self.vdes, self.delay,
                                               self.start_delay, self.ring,
                                               self.count, self.a_old, self.stand)]
        # The step's inputs and outputs in buffers of the run's size, their addresses taken
        # once: ``ndarray.ctypes`` builds Python objects each time, and ten of them a step cost
        # more than the compiled step itself and kept the garbage collector busy (a profile of
        # a 10-min all-human run at 2000 veh/h: 14 % of the run in gc, 1.6 % in the property).
        self._inputs = (np.empty(n, np.int64),) + tuple(np.empty(n, np.float64)
                                                        for _ in range(6))
        self._outputs = (np.empty(n, np.float64), np.empty(n, np.int8), np.empty(n, np.int8))
        self._io = [a.ctypes.data for a in self._inputs + self._outputs]
        self._pp = ctypes.byref(self._p)
        self.guard_activations = 0

    def reset(self, k: np.ndarray) -> None:
        """Vehicles ``k`` start afresh (taken over this step): no history, no old acceleration."""
        self.count[k] = 0
        self.a_old[k] = 0.0
        self.stand[k] = -1

    def step(self, k: np.ndarray, speed_mps: np.ndarray, gap_m: np.ndarray,
             leader_speed_mps: np.ndarray, leader_accel_mps2: np.ndarray, u_slower: np.ndarray,
             u_free: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Accelerations (m/s^2), W99 regime codes and guard flags for the humans ``k``."""
        m = len(k)
        for buf, a in zip(self._inputs, (k, speed_mps, gap_m, leader_speed_mps,
                                         leader_accel_mps2, u_slower, u_free)):
            buf[:m] = a
        io = self._io
        n_g = self._lib.human_step(self._pp, m, *io[:7], *self._state, *io[7:])
        self.guard_activations += n_g
        acc, regime, guard = self._outputs
        return acc[:m].copy(), regime[:m].copy(), guard[:m].copy()
