"""The compiled MPC fleet reproduces the Python reference: same commands to 1e-6 m/s^2 (but on
the rare QPs whose residual sits on OSQP's tolerance: see _compare).

A real SUMO run (2000 veh/h, 50 % MPC CAVs: anticipative and connected CAVs, V2V losses) drives
the compiled backend while every call is recorded; the recording (>= 10,000 CAV steps) is then
replayed through a fresh Python backend and a fresh compiled backend, once as recorded and once
with every 37th solve forced to fail (previous-plan and emergency fallbacks).

The same on the shipped multi-lane freeway (workflows/freeway3.toml at its top flow, 70 % CAVs,
its first 100 s): recorded steps with the PV's identity per step, so they include the leader
changes the leader-change rules act on (cut-ins, leaders that leave, merges from the on-ramp,
PVs appearing and vanishing), counted from the recording itself.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.control.mpc.settings import mpc_settings
from pipeline.workflow import load_workflow
from pipeline.control.mpc.fleet import PythonFleet
from pipeline.control.mpc.osqp_backend import ModeWorkspace
from pipeline.control.mpc.replay import RecordingFleet, recorded_outputs, replay
from pipeline.control.status import FailReason, MPCMode, QPStatus
from pipeline.traffic.scenario import Scenario

pytestmark = pytest.mark.integration

if shutil.which("cc") is None:  # pragma: no cover - the compiled backend needs a C compiler
    pytest.skip("no C compiler: the compiled MPC backend cannot be built here",
                allow_module_level=True)

from pipeline.control.mpc.native import NativeFleet  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
HEADER = ROOT / "pipeline/control/mpc/native/mpc_fleet.h"
FREEWAY3 = ROOT / "workflows/freeway3.toml"
NETWORK_RECORD_S = 100.0  # simulated seconds of freeway3 recorded (~50k CAV steps)


def test_status_codes_agree_with_the_c_header():
    text = HEADER.read_text()
    consts = {k: int(v) for k, v in re.findall(r"\b((?:ST|FR|MODE)_[A-Z_]+) = (\d+)", text)}
    assert QPStatus.from_code(consts["ST_SOLVED"]) is QPStatus.SOLVED
    assert QPStatus.from_code(consts["ST_SOLVED_INACCURATE"]) is QPStatus.SOLVED_INACCURATE
    assert QPStatus.from_code(consts["ST_SAFETY_OVERRIDE"]) is QPStatus.SAFETY_OVERRIDE
    assert QPStatus.from_code(consts["ST_STANDSTILL_HOLD"]) is QPStatus.STANDSTILL_HOLD
    names = {"FR_MAX_ITER": FailReason.MAX_ITER_REACHED, "FR_PRIMAL_INFEASIBLE": FailReason.PRIMAL_INFEASIBLE,
             "FR_DUAL_INFEASIBLE": FailReason.DUAL_INFEASIBLE,
             "FR_SOLVED_INACCURATE": FailReason.SOLVED_INACCURATE, "FR_NON_FINITE": FailReason.NON_FINITE,
             "FR_FORCED_FAILURE": FailReason.FORCED_FAILURE, "FR_OTHER": FailReason.OTHER}
    assert len(names) == len(FailReason)
    for key, reason in names.items():
        assert QPStatus.from_code(consts["ST_FALLBACK_PREV_PLAN"] + consts[key]) is QPStatus.fallback(True, reason)
        assert QPStatus.from_code(consts["ST_FALLBACK_EMERGENCY"] + consts[key]) is QPStatus.fallback(False, reason)
    for key, mode in (("MODE_FREE", MPCMode.FREE), ("MODE_ANTICIPATIVE", MPCMode.ANTICIPATIVE),
                      ("MODE_CONNECTED", MPCMode.CONNECTED)):
        assert mode.code == consts[key]


class _Enough(Exception):
    """Raised by _RecordUntil to end the run once enough is recorded."""


class _RecordUntil(RecordingFleet):
    """Records like RecordingFleet and ends the run (by raising) after ``until_s``."""

    def __init__(self, inner, until_s: float) -> None:
        super().__init__(inner)
        self.until_s = until_s

    def step(self, time_s, *arrays, leader_key=None):
        if time_s > self.until_s:
            raise _Enough
        return super().step(time_s, *arrays, leader_key=leader_key)


@pytest.fixture(scope="module")
def network_recording():
    from pipeline.traffic.scenario import make_demand
    from pipeline.traffic.sim import run_scenario

    wf = load_workflow(str(FREEWAY3), ["study.duration_s=10"])
    settings = mpc_settings(wf)
    sc = Scenario(max(wf.study.flows_vph), 0.7, 1, "mpc", wf.cav.max_speed_mps)
    fleet = _RecordUntil(NativeFleet(settings), NETWORK_RECORD_S)
    with pytest.raises(_Enough):
        run_scenario(wf, sc, fleet=fleet)
    return settings, fleet.recording, make_demand(wf, sc)


def _leader_changes(rec, demand) -> dict[str, int]:
    """Count, per CAV from one step to the next: a different PV nearer than the last one
    (cut_in; merge_from_ramp if the new PV came from the on-ramp), a different PV farther
    away (leaves), a PV after none (appears), none after a PV (vanishes)."""
    counts = dict.fromkeys(("cut_in", "merge_from_ramp", "leaves", "appears", "vanishes"), 0)
    from_ramp = np.array([demand.routes[r][0] == "ramp_in" for r in demand.route_index])
    last: dict[int, tuple[int | None, float]] = {}
    for ev in rec.events:
        if ev[0] == "start":
            last.pop(ev[1], None)
        if ev[0] != "step":
            continue
        ins = ev[2]
        gaps = ins["leader_rear_m"] - ins["position_m"]
        for slot, key, gap in zip(ins["slot"].tolist(), ins["leader_key"].tolist(), gaps.tolist()):
            key = None if gap != gap else key
            if slot in last:
                k0, g0 = last[slot]
                if k0 is None and key is not None:
                    counts["appears"] += 1
                elif k0 is not None and key is None:
                    counts["vanishes"] += 1
                elif key != k0 and gap < g0:
                    counts["cut_in"] += 1
                    counts["merge_from_ramp"] += bool(key >= 0 and from_ramp[key])
                elif key != k0:
                    counts["leaves"] += 1
            last[slot] = (key, gap)
    return counts


def test_network_replay_with_leader_changes_gives_the_same_commands(network_recording,
                                                                   monkeypatch):
    settings, rec, demand = network_recording
    changes = _leader_changes(rec, demand)
    assert changes["cut_in"] >= 30 and changes["leaves"] >= 30, changes
    assert changes["merge_from_ramp"] >= 3 and changes["appears"] >= 5, changes
    assert changes["vanishes"] >= 5, changes
    # The leader-change rules run in this recording: CAV steps at which the Python reference
    # starts or continues a relaxation episode (a cut-in or merge). Few need the bound relaxed
    # (SUMO's lane changers mostly leave gaps the QP can meet), so this also checks below that
    # some commands depend on the rules; tests/unit/control/mpc/test_mpc_leader_change.py drives both
    # backends through relaxed bounds and the graded safety branch by hand.
    from pipeline.control.mpc.controller import MPCController

    relax, episodes = MPCController._relax_for_new_leader, [0]

    def counting(self, *a):
        relax(self, *a)
        episodes[0] += self._relax_leader_id is not None

    monkeypatch.setattr(MPCController, "_relax_for_new_leader", counting)
    py = replay(PythonFleet(settings), rec)
    nat = replay(NativeFleet(settings), rec)
    assert episodes[0] >= 30, episodes
    modes = np.bincount(py["mode"], minlength=3)
    assert modes.min() > 500, modes  # free road, anticipative and connected all present
    _compare(py, nat, _cap(settings))
    _compare(recorded_outputs(rec), nat)
    off = replay(NativeFleet(dataclasses.replace(settings, cut_in_decel_mps2=0.0)), rec)
    changed = int((np.abs(off["accel_mps2"] - nat["accel_mps2"]) > 1e-6).sum())
    assert changed >= 5, (f"only {changed} commands depend on the leader-change rules: the "
                          "recording no longer tests them; record another scenario/seed")


def _force_python_failures(monkeypatch, every: int) -> None:
    orig = ModeWorkspace.solve
    calls = {"n": 0}

    def failing(self, v0, t, d, force_fail=False):
        calls["n"] += 1
        return orig(self, v0, t, d, force_fail=(calls["n"] % every == 0))

    monkeypatch.setattr(ModeWorkspace, "solve", failing)


# Rounding: the compiled kernels sum in another order than numpy, so on a QP whose residual sits
# on OSQP's tolerance one backend stops at a termination check that the other passes, and on a
# QP that runs to its iteration cap (hard phase + soft phase) the last iterate decides between
# "solved inaccurate" and the previous plan's fallback. Measured on the default human model's
# traffic (issue 18): 1 such step in 36,282 on the 2000 veh/h road with the adaptive check off
# (25 against 20 iterations, commands 8e-6 m/s^2 apart); 5 in 50,300 on freeway3, one CAV on
# five consecutive steps of a hard soft-phase QP (1970 / 2010 / 3750 against 4150 iterations,
# or both at the 4150 cap with different verdicts; commands up to 0.24 m/s^2 apart). Between the
# Python reference and the compiled backend such borderline steps (iteration counts that differ,
# or both at the cap) are allowed, at most FLIP_SHARE of all steps; every other step must agree
# exactly. A run and its own replay (same backend) must agree everywhere.
FLIP_SHARE = 2e-4


def _compare(a: dict, b: dict, cap: int | None = None) -> None:
    """``cap``: the iteration cap of the settings (flips allowed, see above); None: exact."""
    np.testing.assert_array_equal(a["mode"], b["mode"])
    n = len(a["mode"])
    if cap is None:
        same = np.ones(n, bool)
    else:
        same = (a["iterations"] == b["iterations"]) & ~((a["iterations"] >= cap)
                                                        & (b["iterations"] >= cap))
    assert (~same).mean() <= FLIP_SHARE, (int((~same).sum()), n)
    np.testing.assert_array_equal(a["status"][same], b["status"][same])
    assert np.abs(a["accel_mps2"] - b["accel_mps2"])[same].max() <= 1e-6
    np.testing.assert_array_equal(a["slack_active"][same], b["slack_active"][same])


def _cap(settings) -> int:
    return settings.osqp.max_iter + settings.osqp.soft_max_iter


def test_replay_gives_the_same_commands(recording):
    settings, rec = recording
    assert rec.n_vehicle_steps >= 10_000
    py = replay(PythonFleet(settings), rec)
    nat = replay(NativeFleet(settings), rec)
    modes = np.bincount(py["mode"], minlength=3)
    assert modes[MPCMode.ANTICIPATIVE.code] > 1000 and modes[MPCMode.CONNECTED.code] > 1000
    _compare(py, nat, _cap(settings))
    # The closed-loop run itself (the compiled backend) is reproduced by its replay.
    _compare(recorded_outputs(rec), nat)


def test_replay_with_failures_gives_the_same_fallbacks(recording, monkeypatch):
    settings, rec = recording
    nat = replay(NativeFleet(settings, force_fail_every=37), rec)
    _force_python_failures(monkeypatch, 37)
    py = replay(PythonFleet(settings), rec)
    _compare(py, nat, _cap(settings))
    statuses = {QPStatus.from_code(int(c)) for c in np.unique(py["status"])}
    assert QPStatus.FALLBACK_PREV_PLAN_FORCED_FAILURE in statuses
    # ... and the emergency law (a vehicle whose first solve fails has no previous plan).
    assert QPStatus.FALLBACK_EMERGENCY_FORCED_FAILURE in statuses
    is_fb = np.array([s.is_fallback for s in QPStatus])[py["status"]]
    assert is_fb.sum() >= len(py["status"]) // 40  # every 37th solve (standstill holds solve none)


def test_network_replay_with_failures_gives_the_same_fallbacks(network_recording, monkeypatch):
    # Fallbacks behind a changed leader use the relaxation state too (the graded branch of the
    # kinematic check decides whether the previous plan's command may stand).
    settings, rec, _ = network_recording
    nat = replay(NativeFleet(settings, force_fail_every=37), rec)
    _force_python_failures(monkeypatch, 37)
    py = replay(PythonFleet(settings), rec)
    _compare(py, nat, _cap(settings))
    statuses = {QPStatus.from_code(int(c)) for c in np.unique(py["status"])}
    assert QPStatus.FALLBACK_PREV_PLAN_FORCED_FAILURE in statuses
    assert QPStatus.FALLBACK_EMERGENCY_FORCED_FAILURE in statuses


def test_auto_falls_back_to_python_and_says_why(monkeypatch):
    from pipeline.control.mpc import MPCSettings
    from pipeline.control.mpc.fleet import make_fleet
    from pipeline.errors import BuildError

    fleet, note = make_fleet(MPCSettings(), "auto")
    assert fleet.backend == "native" and note == "native"
    monkeypatch.setenv("CC", "no-such-compiler")
    fleet, note = make_fleet(MPCSettings(), "auto")
    assert fleet.backend == "python" and "no C compiler" in note
    with pytest.raises(BuildError, match="no C compiler"):
        make_fleet(MPCSettings(), "native")


def test_build_products_stay_out_of_the_fingerprinted_sources():
    # pipeline/control is hashed into the traffic fingerprint: a build there would make every
    # trajectory partition look stale to the next run.
    from pipeline.control.mpc.native.build import BUILD_ROOT
    from pipeline.paths import source_path
    from pipeline.provenance import STAGE_SOURCES

    for rel in STAGE_SOURCES["traffic"]:
        assert not BUILD_ROOT.resolve().is_relative_to(source_path(rel).resolve())


MERGE_FLOWS = """    <route id="ab" edges="a b"/>
    <flow id="l0" route="ab" begin="0" end="60" period="2.2" departLane="0" departSpeed="desired"/>
    <flow id="l1" route="ab" begin="1" end="60" period="2.2" departLane="1" departSpeed="desired"/>"""


def test_network_run_uses_the_compiled_backend_by_default_and_python_on_request(tmp_path):
    # A two-lane road narrowing to one (written here): every vehicle of lane 1 merges in front
    # of lane 0's traffic. mpc.backend was refused with road.network before the compiled
    # backend had the leader-change rules; now "auto" picks it and the run says so.
    from pipeline.traffic.sim import run_scenario
    from tests.integration.netfiles import routes, two_lane_net

    net, rou = two_lane_net(tmp_path / "m.net.xml"), routes(tmp_path / "m.rou.xml", MERGE_FLOWS)
    wf_path = tmp_path / "m.toml"
    wf_path.write_text(f"""[study]
name = "m"
out = "{tmp_path / 'out'}"
duration_s = 20
[road]
network = "{net}"
routes = ["{rou}"]
boundary_m = 50
""")
    runs = {}
    for backend in ("auto", "native", "python"):
        wf = load_workflow(wf_path, [f"mpc.backend={backend}"])
        sc = Scenario(max(wf.study.flows_vph), 1.0, 1, "mpc", wf.cav.max_speed_mps)
        runs[backend] = run_scenario(wf, sc)
    assert runs["auto"].mpc_backend == "native"
    assert runs["native"].mpc_backend == "native (requested)"
    assert runs["python"].mpc_backend == "python (requested)"
    assert runs["auto"].lane_changes >= 5  # the merges happened
    for r in runs.values():
        assert r.collisions == 0 and r.cav_steps > 1000
    a, b = (runs[k].trajectory.to_pandas().sort_values(["vehicle_id", "time_s"])
            for k in ("native", "python"))
    assert len(a) == len(b)
    assert runs["native"].fallback_steps == runs["python"].fallback_steps
    # Closed loop: the backends' commands differ by rounding only (the replay tests), which
    # SUMO's double arithmetic carries into positions at that level on a run this short.
    assert np.abs(a["position_m"].to_numpy() - b["position_m"].to_numpy()).max() < 1e-6
    assert (a["lane_index"].to_numpy() == b["lane_index"].to_numpy()).all()


def test_osqp_iteration1_patch_applies_to_the_pinned_osqp():
    # The compiled OSQP skips the residuals of iteration 1 (build.py: a pure saving, the replay
    # tests above check the iterates are unchanged); with another osqp release the line may
    # move and the saving silently disappear.
    import sys

    import pipeline.control.mpc.native  # noqa: F401 - the package shadows its build module
    build = sys.modules["pipeline.control.mpc.native.build"]
    assert build.osqp_patch_applies()
    text = build._osqp_c_sources()[build._PATCH_FILE]
    assert build._PATCH_OLD not in text and text.count(build._PATCH_NEW) == 1


def _predicted_check(rec, out: dict, configured: int) -> np.ndarray:
    """The termination-check interval each CAV step's hard QP should have used under
    ``MPCSettings.adaptive_check_termination``, derived here from the step outputs alone (not
    from the backends' state): per (slot, workspace) the previous solve's interval, total
    iterations and status; 1 after a SOLVED solve of at most ``configured`` iterations run at
    ``configured``, or of at most 2 run at 1; else ``configured`` (a fresh vehicle, or a
    workspace's first solve, uses ``configured``). 0 = no solve."""
    pred = np.zeros(len(out["status"]), np.int64)
    prev: dict[tuple[int, bool], int] = {}
    solved = {QPStatus.SOLVED.code, QPStatus.SAFETY_OVERRIDE.code}
    i = 0
    for ev in rec.events:
        if ev[0] == "start":
            for key in [k for k in prev if k[0] == ev[1]]:
                del prev[key]
        if ev[0] != "step":
            continue
        for slot in ev[2]["slot"].tolist():
            iters = int(out["iterations"][i])
            if iters > 0:
                key = (slot, bool(out["mode"][i] == MPCMode.CONNECTED.code))
                pred[i] = cur = prev.get(key, configured)
                limit = configured if cur == configured else 2
                prev[key] = 1 if (int(out["status"][i]) in solved and iters <= limit) else configured
            i += 1
    return pred


def test_adaptive_check_rule_constant_agrees_with_the_c_source():
    from pipeline.control.mpc.osqp_backend import FAST_CHECK_KEEP_ITERS

    text = (ROOT / "pipeline/control/mpc/native/osqp_backend.c").read_text()
    found = re.findall(r"#define FAST_CHECK_KEEP_ITERS (\d+)", text)
    assert found == [str(FAST_CHECK_KEEP_ITERS)]
    assert FAST_CHECK_KEEP_ITERS == 2  # _predicted_check below uses 2


def test_adaptive_check_termination_acts_in_both_backends(recording):
    # Issue 13: a QP whose previous solve converged at the first termination check checks every
    # iteration next time. Off, OSQP checks every 5th iteration, so every iteration count is a
    # multiple of 5; on, the steps predicted (from the outputs, by hand) to check every
    # iteration mostly converge in 1-4 iterations, and both backends still agree exactly.
    settings, rec = recording
    configured = settings.osqp.check_termination
    assert configured == 5 and settings.adaptive_check_termination
    off_settings = dataclasses.replace(settings, adaptive_check_termination=False)
    on = {"python": replay(PythonFleet(settings), rec), "native": replay(NativeFleet(settings), rec)}
    off = {"python": replay(PythonFleet(off_settings), rec),
           "native": replay(NativeFleet(off_settings), rec)}
    for runs in (on, off):
        _compare(runs["python"], runs["native"], _cap(settings))
    it_off = off["native"]["iterations"]
    assert (it_off[it_off > 0] % configured == 0).all()
    assert (it_off[it_off > 0] >= configured).all()
    it_on = on["native"]["iterations"]
    pred = _predicted_check(rec, on["native"], configured)
    fast, slow = pred == 1, pred == configured
    # Measured on this 50 % recording: ~4000 of 36044 steps predicted fast, ~60 % of them in
    # 1-4 iterations (~1600 in one); every step predicted slow a multiple of 5.
    assert fast.sum() >= 2000, fast.sum()
    assert (it_on[fast] < configured).mean() >= 0.45, (it_on[fast] < configured).mean()
    assert (it_on[fast] == 1).sum() >= 1000, (it_on[fast] == 1).sum()
    # Predicted at the configured interval: the hard QP checked every 5th iteration only.
    hard_only = slow & ~on["native"]["slack_active"].astype(bool)
    assert hard_only.sum() >= 10_000, hard_only.sum()
    assert (it_on[hard_only] % configured == 0).all()
    # Same controller to within OSQP's tolerance: commands on vs off differ by little.
    assert np.abs(on["native"]["accel_mps2"] - off["native"]["accel_mps2"]).max() < 0.05
    assert it_on.sum() < it_off.sum()
