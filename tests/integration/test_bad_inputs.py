"""The bad-input corpus: careless edits, damaged files and wrong flags, each through the CLI.

Every case asserts the exit code (``pipeline.errors.ExitCode``), the one-line message (no
traceback) and what happened to the data already in the output folder: unchanged (a hash of
every file before and after) or correctly recomputed. The shared fixture is one small real
study made once per session (SUMO all-human at 1500 veh/h, 150 s measured, and the energy of
its vehicles through the real FMUs); each case works on a copy of it.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from pipeline import schema as schema_mod
from pipeline import catalog, store
from pipeline.cli import main
from pipeline.energy.status import parse_status, row_texts
from pipeline.errors import ExitCode

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
SMOKE = str(ROOT / "workflows" / "smoke.toml")
BASE = ["--set", "study.penetrations=[0.0]", "--set", "study.duration_s=150"]
SID = "f1500_p000_s1_human"


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """``pipeline ARGV`` in this process; (exit code, stderr)."""
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as e:  # argparse usage errors
        code = e.code
    return int(code), capsys.readouterr().err


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    return lines[0]


def snapshot(root: Path) -> dict[str, str]:
    """Hash of every file under ``root`` (the lock file's pid aside)."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="session")
def base_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bad-inputs") / "base"
    for stage in ("traffic", "energy"):
        code = main(["run", stage, "-w", SMOKE, *BASE, "--out", str(out), "--workers", "2",
                     "-q"])
        assert code == ExitCode.OK, stage
    return out


@pytest.fixture
def run_dir(base_run, tmp_path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(base_run, out)
    return out


# ---- config and CLI errors: exit 2, one line, nothing written --------------------------------

def _write(tmp: Path, name: str, data: bytes | str) -> str:
    p = tmp / name
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return str(p)


INPUT_CASES = {
    # id: (argv builder(tmp) -> argv tail after "run <stage>", stage, message regex)
    "workflow-is-a-folder": (lambda t: ["-w", str(t)], "traffic", r"is a folder"),
    "workflow-not-utf8": (lambda t: ["-w", _write(t, "w.toml", b"\xff\xfe[study]\n")],
                          "traffic", r"not a UTF-8 text file"),
    "workflow-missing": (lambda t: ["-w", str(t / "nope.toml")], "traffic",
                         r"workflow file not found"),
    "workflow-bad-toml": (lambda t: ["-w", _write(t, "w.toml", "[study\n")], "traffic",
                          r"not valid TOML"),
    "unknown-section": (lambda t: ["-w", _write(t, "w.toml", "[stduy]\nname='x'\n")],
                        "traffic", r"unknown section \[stduy\]"),
    "unknown-key": (lambda t: ["-w", SMOKE, "--set", "study.durations_s=60"], "traffic",
                    r"unknown key 'study.durations_s'"),
    "wrong-type": (lambda t: ["-w", SMOKE, "--set", 'study.duration_s="long"'], "traffic",
                   r"'study.duration_s' must be a number"),
    "out-of-range": (lambda t: ["-w", SMOKE, "--set", "study.duration_s=1"], "traffic",
                     r"'study.duration_s' = 1.0 is out of range"),
    "not-finite": (lambda t: ["-w", SMOKE, "--set", "study.duration_s=nan"], "traffic",
                   r"must be finite"),
    "flows-same-id": (lambda t: ["-w", SMOKE, "--set", "study.flows_vph=[1500.2,1500.4]"],
                      "traffic", r"1500.2 and 1500.4, which give the same scenario id"),
    "penetrations-same-id": (lambda t: ["-w", SMOKE, "--set", "study.penetrations=[0.501,0.504]"],
                             "traffic", r"0.501 and 0.504, which give the same scenario id"),
    "duplicate-flows": (lambda t: ["-w", SMOKE, "--set", "study.flows_vph=[1500,1500]"],
                        "traffic", r"duplicate entries"),
    "empty-list": (lambda t: ["-w", SMOKE, "--set", "study.flows_vph=[]"], "traffic",
                   r"must be a non-empty list"),
    "bool-as-string": (lambda t: ["-w", SMOKE, "--set", 'normalisation.enabled="false"'],
                       "study", r"'normalisation.enabled' must be true or false"),
    "boundary-too-large": (lambda t: ["-w", SMOKE, "--set", "road.boundary_m=2000"], "traffic",
                           r"'road.boundary_m' = 2000.0 leaves no control volume"),
    # SUMO's W99 commits to its acceleration for action_step_s (issue 18: only that model)
    "headway-below-reaction": (lambda t: ["-w", SMOKE, "--set", "humans.cc1_shift_s=0.2",
                                          "--set", "humans.model=sumo-w99"],
                               "traffic", r"humans.cc1_shift_s' = 0.2 is below"),
    "reaction-range-reversed": (lambda t: ["-w", SMOKE, "--set", "humans.reaction_min_s=1.2"],
                                "traffic", r"'humans.reaction_min_s' = 1.2 is above"),
    "bad-override-syntax": (lambda t: ["-w", SMOKE, "--set", "duration"], "traffic",
                            r"override 'duration': expected section.key=value"),
    "unknown-powertrain": (lambda t: ["-w", SMOKE, "--set", 'energy.powertrains=["fcev"]'],
                           "energy", r"'energy.powertrains' names 'fcev', which is neither built in"),
    "mpc-unknown-key": (lambda t: ["-w", SMOKE, "--set", "mpc.horizon=3"], "traffic",
                        r"unknown key 'mpc.horizon'"),
    "mpc-horizon-not-int": (lambda t: ["-w", SMOKE, "--set", "mpc.anticipative.horizon_stages=2.5"],
                            "traffic", r"'mpc.anticipative.horizon_stages' must be an integer"),
    "mpc-bool-as-string": (lambda t: ["-w", SMOKE, "--set", 'mpc.connected_enabled="false"'],
                           "traffic", r"'mpc.connected_enabled' must be true or false"),
    "workers-negative": (lambda t: ["-w", SMOKE, "--workers", "-2"], "energy",
                         r"--workers -2: expected a whole number >= 1"),
    "workers-zero": (lambda t: ["-w", SMOKE, "--workers", "0"], "traffic",
                     r"--workers 0: expected a whole number >= 1"),
    "workers-text": (lambda t: ["-w", SMOKE, "--workers", "two"], "traffic",
                     r"--workers 'two': expected a whole number"),
    "scheduler-not-a-url": (lambda t: ["-w", SMOKE, "--scheduler", "notaurl"], "study",
                            r"--scheduler 'notaurl': expected a dask scheduler address"),
    "scheduler-bad-port": (lambda t: ["-w", SMOKE, "--scheduler", "tcp://localhost:99999"],
                           "energy", r"expected a dask scheduler address"),
    "out-empty": (lambda t: ["-w", SMOKE, "--out", ""], "traffic",
                  r"--out: empty output folder name"),
    "out-is-a-file": (lambda t: ["-w", SMOKE, "--out", _write(t, "f.txt", "mine")], "traffic",
                      r"f.txt: --out is an existing file, not a folder"),
    "energy-without-traffic": (lambda t: ["-w", SMOKE, "--out", str(t / "new")], "energy",
                               r"new: no such output folder \(run the traffic stage first\)"),
    "declared-shadows-builtin": (lambda t: ["-w", _write(t, "w.toml", Path(SMOKE).read_text()
                                                         + '\n[powertrains.ev]\nfmu = "x.fmu"\n'
                                                         'speed_input = "v"\n')], "energy",
                                 r"\[powertrains.ev\]: 'ev' is a built-in powertrain"),
    "no-workflow-flag": (lambda t: ["--out", str(t / "o")], "traffic",
                         r"the following arguments are required: --workflow"),
    # issue 21: bring your own
    "short-window": (lambda t: ["-w", SMOKE, "--set", "study.duration_s=100"], "study",
                     r"'study.duration_s' = 100 s is shorter than one traverse of the control "
                     r"volume \(2650 m .* 107.8 s\).*at least 108"),
    "short-window-traffic": (lambda t: ["-w", SMOKE, "--set", "study.duration_s=60"], "traffic",
                             r"'study.duration_s' = 60 s is shorter than one traverse"),
    "controller-broken-class": (lambda t: ["-w", _controller_wf(t, "ctrl.py:Nope")], "traffic",
                                r"'controllers.gap.class' = 'ctrl.py:Nope': ctrl.py defines no "
                                r"'Nope'"),
    "controller-import-error": (lambda t: ["-w", _controller_wf(t, "ctrl.py:Ctrl", "import nope\n")],
                                "study", r"importing ctrl.py failed \(ModuleNotFoundError"),
    "controller-bad-parameters": (lambda t: ["-w", _controller_wf(t, "ctrl.py:Ctrl", params="{ k = 1 }")],
                                  "traffic", r"'controllers.gap.parameters' do not fit Ctrl.__init__"),
    "controller-undeclared": (lambda t: ["-w", SMOKE, "--set", 'study.cav_controllers=["gap"]'],
                              "traffic", r"'study.cav_controllers' = 'gap' is not allowed"),
    "fmu-wrong-units": (lambda t: ["-w", _units_wf(t, "J")], "energy",
                        r"\[powertrains.my_ev\] key 'electricity_unit' = 'J' contradicts ev.fmu, "
                        r"which declares 'electricity_kwh' \(electricity_output\) in 'kWh'"),
    "fcd-gz-bad-speed": (lambda t: ["-w", SMOKE, "--trajectories", _bad_fcd_gz(t)], "energy",
                         r"fcd.xml.gz:4: vehicle 'v0' attribute 'speed' is 'fast', not a finite "
                         r"number"),
}


def _bad_fcd_gz(t: Path) -> str:
    import gzip

    p = t / "fcd.xml.gz"
    with gzip.open(p, "wt") as f:
        f.write('<?xml version="1.0" encoding="UTF-8"?>\n<fcd-export>\n'
                '    <timestep time="0.00">\n'
                '        <vehicle id="v0" x="5.1" y="-1.6" speed="fast" pos="5.1" lane="a_0"/>\n'
                '    </timestep>\n</fcd-export>\n')
    return str(p)


def _controller_wf(t: Path, ref: str, head: str = "", params: str = "{}") -> str:
    (t / "ctrl.py").write_text(head + "class Ctrl:\n    def __init__(self, gain=0.5):\n"
                               "        self.gain = gain\n"
                               "    def step(self, time_s, ego, leader, desired_speed_mps):\n"
                               "        return 0.0\n")
    return _write(t, "w.toml", f'[study]\npenetrations = [0.5]\nduration_s = 150\n'
                               f'cav_controllers = ["gap"]\n[controllers.gap]\nclass = "{ref}"\n'
                               f"parameters = {params}\n")


def _units_wf(t: Path, unit: str) -> str:
    from pipeline.fmus import build as fmu_build

    fmu = fmu_build.build_fmu("ev", t / "fmu-build", fmi=2)
    return _write(t, "w.toml", f'[energy]\npowertrains = ["my_ev"]\n[powertrains.my_ev]\n'
                               f'fmu = "{fmu}"\nspeed_input = "speed_demand_mps"\n'
                               f'electricity_output = "electricity_kwh"\n'
                               f'electricity_unit = "{unit}"\nspeed_output = "speed_mps"\n')


@pytest.mark.parametrize("case", sorted(INPUT_CASES))
def test_input_error_is_one_line_exit_2_nothing_written(case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    build, stage, pattern = INPUT_CASES[case]
    argv = build(tmp_path)
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    before = snapshot(tmp_path)
    code, err = run_cli(["run", stage, *argv, "-q"], capsys)
    assert code == ExitCode.INPUT, err
    assert re.search(pattern, one_line(err)), err
    assert snapshot(tmp_path) == before
    assert not (tmp_path / "out").exists()


def test_unreachable_scheduler_fails_fast(tmp_path, capsys):
    t0 = time.perf_counter()
    code, err = run_cli(["run", "study", "-w", SMOKE, "--scheduler", "tcp://127.0.0.1:1",
                         "--out", str(tmp_path / "out"), "-q"], capsys)
    assert code == ExitCode.INPUT
    assert "no dask scheduler answered within 5 s" in one_line(err)
    assert time.perf_counter() - t0 < 20  # dask's default: 30 s and a long traceback
    assert not (tmp_path / "out").exists()


def test_home_in_study_out_is_expanded(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    code, err = run_cli(["run", "energy", "-w", SMOKE, "--set", 'study.out="~/x"', "-q"], capsys)
    assert code == ExitCode.INPUT
    assert f"{tmp_path / 'home' / 'x'}: no such output folder" in one_line(err)
    assert not (tmp_path / "~").exists()


def test_read_only_output_folder(tmp_path, capsys):
    if os.geteuid() == 0:  # root ignores permission bits; sysfs refuses new files even to root
        target = Path("/sys/kernel")
    else:
        target = tmp_path / "ro"
        target.mkdir()
        target.chmod(0o555)
    before = snapshot(tmp_path)
    code, err = run_cli(["run", "traffic", "-w", SMOKE, "--out", str(target), "-q"], capsys)
    assert code == ExitCode.INPUT
    line = one_line(err)
    assert str(target) in line and ("not writable" in line or "cannot write" in line), line
    assert snapshot(tmp_path) == before


def test_unknown_plot_scenario_and_report_without_folder(tmp_path, run_dir, capsys):
    code, err = run_cli(["plot", "--out", str(run_dir), "-s", "f9999_p000_s1_human"], capsys)
    assert code == ExitCode.INPUT and "no scenario 'f9999_p000_s1_human'" in one_line(err)
    code, err = run_cli(["report", "--out", str(tmp_path / "nothing")], capsys)
    assert code == ExitCode.INPUT and "no such output folder" in one_line(err)
    assert not (tmp_path / "nothing").exists()


# ---- staleness: changed settings on an existing folder -------------------------------------

STALE_CASES = {
    # id: (stage, overrides, message regex)
    "energy-boundary": ("energy", ["road.boundary_m=100"],
                        r"trajectories \(e.g. f1500_p000_s1_human\) were made with "
                        r"road.boundary_m=500.0, this run has 100.0; rerun the traffic stage"),
    "energy-powertrains": ("energy", ['energy.powertrains=["cv"]'],
                           r"energy partitions .* were made with energy.powertrains="
                           r"\[\"cv\",\"ev\",\"hev\"\], this run has \[\"cv\"\]"),
    "energy-min-duration": ("energy", ["energy.min_duration_s=30"],
                            r"energy.min_duration_s=20.0, this run has 30.0.*; rerun with "
                            r"--rerun-stale to recompute the 1 stale partition"),
    "energy-ramp": ("energy", ["energy.ramp_accel_mps2=2.0"],
                    r"energy.ramp_accel_mps2=1.5, this run has 2.0"),
    "traffic-duration": ("traffic", ["study.duration_s=160"],
                         r"traffic partitions .* study.duration_s=150.0, this run has 160.0"),
    "traffic-human-param": ("traffic", ["humans.cc2_m=5.0"],
                            r"humans.cc2_m=4.0, this run has 5.0"),
    "traffic-vehicle": ("traffic", ["vehicle.accel_b1=2.2"],
                        r"vehicle.accel_b1=2.0, this run has 2.2"),
    "study-powertrains": ("study", ['energy.powertrains=["cv","ev"]'],
                          r"energy partitions .* energy.powertrains="),
    "study-seed-other-settings": ("study", ["study.seeds=[1,2]", "road.speed_limit_mps=25"],
                                  r"traffic partitions .* road.speed_limit_mps=24.5872, this "
                                  r"run has 25.0"),
}


@pytest.mark.parametrize("case", sorted(STALE_CASES))
def test_changed_settings_stop_with_stale_and_write_nothing(case, run_dir, capsys):
    stage, overrides, pattern = STALE_CASES[case]
    sets = [a for o in overrides for a in ("--set", o)]
    before = snapshot(run_dir)
    code, err = run_cli(["run", stage, "-w", SMOKE, *BASE, *sets, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.STALE, err
    assert re.search(pattern, one_line(err)), err
    assert snapshot(run_dir) == before


def test_deleted_manifest_still_detects_stale_traffic(run_dir, capsys):
    (run_dir / "manifest.json").unlink()
    before = snapshot(run_dir)
    code, err = run_cli(["run", "traffic", "-w", SMOKE, *BASE, "--set", "study.duration_s=120",
                         "--out", str(run_dir), "-q"], capsys)
    assert code == ExitCode.STALE
    assert "study.duration_s=150.0, this run has 120.0" in one_line(err)
    assert snapshot(run_dir) == before


def test_unchanged_rerun_and_irrelevant_key_change_keep_everything(run_dir, capsys):
    before = snapshot(run_dir)
    data = {k: v for k, v in before.items() if k != "manifest.json"}
    for extra in ([], ["--set", "energy.vehicles_per_task=7"], ["--set", "road.cell_time_s=20"]):
        code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, *extra, "--out", str(run_dir),
                             "-q"], capsys)
        assert code == ExitCode.OK, err
        after = snapshot(run_dir)
        assert {k: v for k, v in after.items() if k not in ("manifest.json",)} == data


def test_rerun_stale_recomputes_exactly_the_stale_partitions(run_dir, capsys):
    traj = snapshot(run_dir / "trajectories")
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--set", 'energy.powertrains=["cv"]',
                         "--rerun-stale", "--out", str(run_dir), "-q"], capsys)
    assert code == ExitCode.OK, err
    energy = store.read_partition(run_dir, "energy", SID)
    assert set(energy["powertrain"]) == {"cv"}
    fp = store.read_fingerprint(store.partition_path(run_dir, "energy", SID))
    assert fp.config["energy.powertrains"] == ["cv"]
    manifest = store.read_json(run_dir / "manifest.json")
    assert manifest["partitions"][f"energy/scenario_id={SID}"]["digest"] == fp.digest
    assert manifest["config"]["energy"]["powertrains"] == ["cv"]
    assert snapshot(run_dir / "trajectories") == traj  # the inputs were not touched


def test_fingerprints_in_metadata_and_manifest(run_dir):
    manifest = store.read_json(run_dir / "manifest.json")
    for rel in (f"trajectories/scenario_id={SID}", f"energy/scenario_id={SID}"):
        fp = store.read_fingerprint(run_dir / rel / store.PART_NAME)
        assert manifest["partitions"][rel]["digest"] == fp.digest
    traj = store.read_fingerprint(store.partition_path(run_dir, "trajectories", SID))
    energy = store.read_fingerprint(store.partition_path(run_dir, "energy", SID))
    assert traj.config["study.duration_s"] == 150.0 and traj.scenario["flow_vph"] == 1500.0
    assert "energy.powertrains" not in traj.config  # traffic does not depend on energy keys
    assert energy.inputs["trajectories"] == traj.digest
    assert set(energy.fmus) == {"cv", "ev", "hev"} and energy.code["sources"]
    fleet = store.read_fingerprint(run_dir / "fleet.parquet")
    assert fleet.inputs == {SID: energy.digest}


# ---- damaged files -------------------------------------------------------------------------

def _flip_middle(path: Path, n: int = 64) -> None:
    """Damage bytes inside the largest column chunk's pages (not the footer)."""
    import pyarrow.parquet as pq

    rg = pq.ParquetFile(path).metadata.row_group(0)
    col = max((rg.column(i) for i in range(rg.num_columns)),
              key=lambda c: c.total_compressed_size)
    b = bytearray(path.read_bytes())
    mid = col.data_page_offset + col.total_compressed_size // 2
    for i in range(mid, min(mid + n, col.data_page_offset + col.total_compressed_size)):
        b[i] ^= 0x5A
    path.write_bytes(bytes(b))


def test_corrupt_trajectory_page_is_quarantined_and_recomputed(run_dir, capsys):
    traj = store.partition_path(run_dir, "trajectories", SID)
    good = store.read_partition(run_dir, "trajectories", SID)
    good_energy = store.read_partition(run_dir, "energy", SID)
    shutil.rmtree(store.partition_dir(run_dir, "energy", SID))  # energy must read it again
    _flip_middle(traj)
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.CORRUPT, err
    line = one_line(err)
    assert str(traj) in line and "checksum" in line and "quarantine" in line, line
    assert not traj.exists() and list((run_dir / "quarantine").rglob("part-0.parquet.*"))
    assert not store.has_partition(run_dir, "energy", SID)  # no rows from damaged bytes
    # the next run recomputes the scenario: same trajectories as before the damage
    code, err = run_cli(["run", "traffic", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    again = store.read_partition(run_dir, "trajectories", SID)
    assert again.equals(good)
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    cols = ["vehicle_id", "powertrain", "status", "distance_m", "energy_mj"]
    assert store.read_partition(run_dir, "energy", SID)[cols].equals(good_energy[cols])


def test_corrupt_energy_partition_is_quarantined_then_recomputed(run_dir, capsys):
    path = store.partition_path(run_dir, "energy", SID)
    good = store.read_partition(run_dir, "energy", SID)
    _flip_middle(path)
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.CORRUPT, err
    assert str(path) in one_line(err) and not path.exists()
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    again = store.read_partition(run_dir, "energy", SID)
    cols = ["vehicle_id", "powertrain", "status", "distance_m", "energy_mj"]
    assert again[cols].equals(good[cols])


def test_truncated_trajectory_footer_is_recomputed_by_traffic(run_dir, capsys):
    traj = store.partition_path(run_dir, "trajectories", SID)
    good = store.read_partition(run_dir, "trajectories", SID)
    traj.write_bytes(traj.read_bytes()[:-100])
    code, err = run_cli(["run", "traffic", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    assert "corrupt Parquet file" in one_line(err) and "moved to" in err
    assert store.read_partition(run_dir, "trajectories", SID).equals(good)


def test_corrupt_manifest_is_moved_aside_and_rebuilt(run_dir, capsys):
    data = {k: v for k, v in snapshot(run_dir).items() if k != "manifest.json"}
    (run_dir / "manifest.json").write_text("{not json")
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    assert "not a valid manifest" in one_line(err)
    after = snapshot(run_dir)
    assert {k: v for k, v in after.items()
            if k != "manifest.json" and not k.startswith("quarantine")} == data
    manifest = store.read_json(run_dir / "manifest.json")
    assert f"energy/scenario_id={SID}" in manifest["partitions"]
    assert f"trajectories/scenario_id={SID}" in manifest["partitions"]
    assert list((run_dir / "quarantine").glob("manifest.json.*"))


# ---- bad trajectories (from another tool) and broken FMUs -----------------------------------

def _ok_vehicle(run_dir: Path) -> str:
    energy = store.read_partition(run_dir, "energy", SID)
    ok = energy.groupby("vehicle_id")["status"].agg(lambda s: (s == "ok").all())
    return sorted(ok[ok].index)[0]


def _damage(df, vid, column, how):
    rows = df.index[df["vehicle_id"] == vid]
    mid = rows[len(rows) // 2]
    if how == "spike":
        df.loc[mid, column] = 1000.0
    elif how == "jump":
        df.loc[rows[rows >= mid], column] += 500.0
    elif how == "nan":
        df.loc[mid, column] = float("nan")
    elif how == "gap":
        k = len(rows) // 2
        df = df.drop(index=rows[k + 1:k + 21])  # 20 samples of this vehicle missing
    return df


TRAJECTORY_CASES = {
    "speed-spike-1000-mps": ("speed_mps", "spike", r"failed: speed 1000(\.0)? m/s above"),
    "position-jump-500-m": ("position_m", "jump", r"failed: position moved 50\d(\.\d)? m in one"),
    "nan-speed": ("speed_mps", "nan", r"failed: NaN in speed_mps"),
    "time-gap": ("time_s", "gap", r"failed: time gap of 2(\.1)? s"),
}


@pytest.mark.parametrize("case", sorted(TRAJECTORY_CASES))
def test_bad_trajectory_fails_its_rows_only(case, run_dir, capsys):
    column, how, pattern = TRAJECTORY_CASES[case]
    good = store.read_partition(run_dir, "energy", SID).set_index(["vehicle_id", "powertrain"])
    vid = _ok_vehicle(run_dir)
    traj = store.read_partition(run_dir, "trajectories", SID).drop(columns="scenario_id")
    bad = _damage(traj, vid, column, how)
    # as written by another tool: no fingerprint; the energy partition is made again
    store.write_partition(run_dir, "trajectories", SID,
                          pa.Table.from_pandas(bad, preserve_index=False))
    shutil.rmtree(store.partition_dir(run_dir, "energy", SID))
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.ROWS_FAILED, err
    assert "3 vehicle-powertrain row(s) failed" in err and "Traceback" not in err
    energy = store.read_partition(run_dir, "energy", SID).set_index(["vehicle_id", "powertrain"])
    mine = energy.loc[vid]
    texts = row_texts(mine.reset_index())
    assert len(mine) == 3 and all(re.match(pattern, x) for x in texts), texts
    assert mine["energy_mj"].isna().all()  # a failed row carries no numbers
    others = energy.drop(index=vid, level=0)
    cols = ["status", "reason", "detail", "distance_m", "energy_mj"]
    pd.testing.assert_frame_equal(others[cols], good.drop(index=vid, level=0)[cols])
    assert (energy["distance_m"].dropna() < 4000).all()  # no 1e308 positions turned into km


def test_garbage_fmu_binary_stops_energy_before_anything(run_dir, tmp_path):
    import zipfile

    from pipeline.fmus import build as fmu_build
    from pipeline.energy.stage import run_energy
    from pipeline.errors import FmuCheckError

    built = fmu_build.ensure_built(ROOT / "fmus")
    dest = tmp_path / "fmus"
    dest.mkdir()
    for name, path in built.items():
        shutil.copy(path, dest / path.name)
    cv = dest / "cv.fmu"
    with zipfile.ZipFile(cv) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    members[f"binaries/{fmu_build.PLATFORM}/cv.so"] = os.urandom(100_000)
    with zipfile.ZipFile(cv, "w") as zf:
        for n, d in members.items():
            zf.writestr(n, d)
    assert fmu_build.stored_hash(cv) == fmu_build.stored_hash(built["cv"])  # the build hash is intact
    shutil.rmtree(store.partition_dir(run_dir, "energy", SID))
    before = snapshot(run_dir / "energy")
    from pipeline.workflow import load_workflow
    wf = load_workflow(SMOKE, [o for o in BASE if o != "--set"])
    with pytest.raises(FmuCheckError) as err:
        run_energy(wf, run_dir, workers=1, progress=False,
                   fmu_paths={p: dest / f"{p}.fmu" for p in ("cv", "ev", "hev")})
    assert err.value.exit_code == ExitCode.FMU_CHECK
    assert "\n" not in str(err.value) and "cv.fmu: the FMU does not load" in str(err.value)
    assert snapshot(run_dir / "energy") == before  # nothing evaluated, nothing written


# ---- failed rows: which are retried ----------------------------------------------------------

def _set_first_status(run_dir: Path, status: str) -> None:
    path = store.partition_path(run_dir, "energy", SID)
    fp = store.read_fingerprint(path)
    table = store.read_table(path, partitioning=None)
    for name, value in zip(("status", "reason", "detail"), parse_status(status).columns()):
        col = table.column(name).to_pylist()
        col[0] = value
        table = table.set_column(table.schema.get_field_index(name), name,
                                 pa.array(col, pa.string()))
    store.write_table_atomic(table.replace_schema_metadata(None), path, fp)


def test_model_error_rows_are_retried(run_dir, capsys):
    good = store.read_partition(run_dir, "energy", SID)
    _set_first_status(run_dir, "failed: cv model error: RuntimeError: worker ran out of memory")
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    assert "evaluated again" in one_line(err)
    assert store.read_partition(run_dir, "energy", SID)["status"].equals(good["status"])


def test_data_failure_rows_are_kept_and_give_rows_failed(run_dir, capsys):
    _set_first_status(run_dir, "failed: NaN in speed_mps (3 of 1500 samples)")
    before = snapshot(run_dir / "energy")
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.ROWS_FAILED, err
    assert "1 vehicle-powertrain row(s) failed" in one_line(err)
    assert snapshot(run_dir / "energy") == before  # deterministic: not recomputed


def test_a_scenario_with_collisions_gives_rows_failed(run_dir, capsys):
    row_path = run_dir / "scenarios" / f"{SID}.parquet"
    fp = store.read_fingerprint(row_path)
    row = store.read_table(row_path)
    i = row.schema.get_field_index("collisions")
    store.write_table_atomic(row.set_column(i, "collisions", pa.array([2], pa.int64()))
                             .replace_schema_metadata(None), row_path, fp)
    # as the stage records what it wrote (else this is an in-place edit, refused as such)
    catalog.update_manifest(run_dir, checksums={f"scenarios/{SID}.parquet":
                                              store.content_digest(row_path)})
    code, err = run_cli(["run", "traffic", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.ROWS_FAILED, err
    assert "2 collision(s)" in one_line(err)


# ---- output folder: ours only where we wrote it ----------------------------------------------

def test_cleanup_removes_only_our_temporaries(run_dir, capsys):
    ours = store.partition_dir(run_dir, "trajectories", SID) / (
        ".part-0.parquet." + "ab" * 16 + ".pipeline-tmp")
    ours.write_bytes(b"half a partition")
    theirs = [run_dir / ".notes.tmp", run_dir / "analysis.tmp",
              store.partition_dir(run_dir, "energy", SID) / ".draft.tmp",
              run_dir / "mine" / (".x." + "cd" * 16 + ".pipeline-tmp")]
    for p in theirs:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("user data")
    code, err = run_cli(["run", "traffic", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    assert not ours.exists()
    assert all(p.read_text() == "user data" for p in theirs)


def test_second_run_on_a_locked_folder_exits_at_once(run_dir, capsys):
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
         "fcntl.flock(fd, fcntl.LOCK_EX); os.ftruncate(fd, 0); "
         "os.write(fd, str(os.getpid()).encode()); print('held', flush=True); time.sleep(60)",
         str(run_dir / ".lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = snapshot(run_dir)
        t0 = time.perf_counter()
        code, err = run_cli(["run", "study", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                            capsys)
        assert code == ExitCode.LOCKED, err
        assert f"in use by another run (pid {holder.pid})" in one_line(err)
        assert time.perf_counter() - t0 < 5
        assert snapshot(run_dir) == before
    finally:
        holder.kill()
        holder.wait()
    fd = os.open(run_dir / ".lock", os.O_RDWR)  # released when the holder died
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.close(fd)


def test_two_real_runs_on_one_folder(run_dir, capsys):
    """A second pipeline run while a first one works on the folder: exits at once naming the
    first one's pid; the first one finishes normally."""
    args = [sys.executable, "-m", "pipeline.cli", "run", "traffic", "-w", SMOKE, *BASE,
            "--set", "study.flows_vph=[1500,1200]", "--workers", "1", "-q", "--out",
            str(run_dir)]
    first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        lock = run_dir / ".lock"
        while time.time() < deadline and lock.read_text().split()[:1] != [str(first.pid)]:
            time.sleep(0.02)
        code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                            capsys)
        assert code == ExitCode.LOCKED, err
        assert f"(pid {first.pid})" in one_line(err)
        _, first_err = first.communicate(timeout=300)
        assert first.returncode == ExitCode.OK, first_err
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert "f1200_p000_s1_human" in store.list_partitions(run_dir, "trajectories")


def test_orphan_energy_partition_is_refused(run_dir, capsys):
    shutil.copytree(store.partition_dir(run_dir, "energy", SID),
                    store.partition_dir(run_dir, "energy", "f9999_p000_s1_human"))
    before = snapshot(run_dir)
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.STALE
    assert "energy/scenario_id=f9999_p000_s1_human" in one_line(err)
    assert snapshot(run_dir) == before


def test_foreign_trajectories_in_the_folder_are_stale_for_traffic(run_dir, capsys):
    table = store.read_table(store.partition_path(run_dir, "trajectories", SID),
                             partitioning=None)
    store.write_partition(run_dir, "trajectories", "f1500_p000_s1_human",
                          table.replace_schema_metadata(None))  # no fingerprint
    before = snapshot(run_dir)
    code, err = run_cli(["run", "traffic", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.STALE
    assert "without a fingerprint" in one_line(err)
    assert snapshot(run_dir) == before


# ---- kill and resume -------------------------------------------------------------------------

def test_killed_traffic_run_resumes_to_the_same_data(run_dir, tmp_path):
    """SIGKILL the CLI (whole process group) after its first new scenario, rerun: the folder
    ends with every scenario once, the old one untouched, nothing half-written."""
    old = snapshot(store.partition_dir(run_dir, "trajectories", SID))
    args = [sys.executable, "-m", "pipeline.cli", "run", "traffic", "-w", SMOKE, *BASE,
            "--set", "study.flows_vph=[1500,1300,1100]", "--workers", "1", "-q",
            "--out", str(run_dir)]
    proc = subprocess.Popen(args, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((run_dir / "scenarios").glob("*.parquet"))) < 2:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    n_at_kill = len(store.list_partitions(run_dir, "trajectories"))
    assert 2 <= n_at_kill < 4, "kill came too late to test resume"
    r = subprocess.run(args, capture_output=True, text=True)
    assert r.returncode == ExitCode.OK, r.stderr
    assert store.list_partitions(run_dir, "trajectories") == [
        "f1100_p000_s1_human", "f1300_p000_s1_human", SID]
    assert snapshot(store.partition_dir(run_dir, "trajectories", SID)) == old
    assert not list(run_dir.rglob("*.pipeline-tmp"))
    manifest = store.read_json(run_dir / "manifest.json")
    for sid in store.list_partitions(run_dir, "trajectories"):
        fp = store.read_fingerprint(store.partition_path(run_dir, "trajectories", sid))
        assert manifest["partitions"][f"trajectories/scenario_id={sid}"]["digest"] == fp.digest


def test_normalised_study_reruns_without_recomputing(tmp_path, capsys):
    """A second `run study` of a normalised study finds everything done: the search replays
    from its stored trials, no partition is stale, the data are unchanged. (A fresh folder:
    normalisation widens the energy stage's speed bound, so the base run's energy would be
    stale here, rightly.)"""
    run_dir = tmp_path / "study"
    args = ["run", "study", "-w", SMOKE, "--set", "study.penetrations=[0.0,0.5]",
            "--set", "study.duration_s=150", "--set", "normalisation.enabled=true",
            "--set", "normalisation.max_iterations=1", "--workers", "2", "-q",
            "--out", str(run_dir)]
    code, err = run_cli(args, capsys)
    assert code == ExitCode.OK, err
    data = {k: v for k, v in snapshot(run_dir).items()
            if k.startswith(("trajectories/", "energy/", "scenarios/", "normalisation/"))
            and not k.endswith("manifest.json")}
    assert any(k.startswith("energy/scenario_id=f1500_p050") for k in data)
    code, err = run_cli(args, capsys)
    assert code == ExitCode.OK, err
    again = {k: v for k, v in snapshot(run_dir).items() if k in data}
    assert again == data


# ---- failure paths (issue 24): never hang, never orphan, never lose silently -----------------

def _cli_argv(*tail: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *tail]


def _run_bounded(argv: list[str], limit_s: float, **kw) -> subprocess.CompletedProcess:
    """Run the CLI in its own session with a time limit; on the limit, kill the whole session
    (a hung run must fail the test, not hang it) and fail."""
    proc = subprocess.Popen(argv, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)
    try:
        out, err = proc.communicate(timeout=limit_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"{' '.join(argv[3:6])}: still running after {limit_s:.0f} s (hung)")
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def _session_pids(sid: int) -> list[int]:
    """Live processes of session ``sid`` (a run started with start_new_session)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[3]) == sid and fields[0] != "Z":  # field 6 of stat: session id
            pids.append(int(d.name))
    return pids


def _wait_for_scenario_processes(sid: int, limit_s: float = 180.0) -> bool:
    """Wait until a run of session ``sid`` simulates: a scenario process of ours exists (or,
    for a process pool without them, its workers have existed for 20 s)."""
    t_end, pool_since = time.time() + limit_s, None
    while time.time() < t_end:
        cmds = []
        for pid in _session_pids(sid):
            try:
                cmds.append(Path(f"/proc/{pid}/cmdline").read_bytes())
            except OSError:
                pass
        if any(b"_child_main" in c for c in cmds):
            return True
        if any(b"multiprocessing" in c for c in cmds):
            pool_since = pool_since or time.time()
            if time.time() - pool_since > 20:
                return True
        time.sleep(0.2)
    return False


def test_failing_partition_write_ends_the_run(tmp_path):
    """A partition path that cannot be created (a file where its folder goes): the stage stops
    with one line naming the scenario and the cause, exit 2, instead of waiting for ever."""
    out = tmp_path / "out"
    (out / "trajectories").mkdir(parents=True)
    (out / "trajectories" / f"scenario_id={SID}").write_text("in the way")
    r = _run_bounded(_cli_argv("run", "traffic", "-w", SMOKE, *BASE, "--workers", "1", "-q",
                               "--out", str(out)), 300)
    assert r.returncode == ExitCode.INPUT, r.stderr
    line = one_line(r.stderr)
    assert f"scenario {SID}" in line and "File exists" in line, line
    assert not list(Path(tempfile.gettempdir()).glob(f"pipeline-dask-{os.getpid()}-*"))


def test_full_disk_ends_the_run(tmp_path):
    """--out on a 1.2 MB tmpfs: the partition write fails with ENOSPC; one line, exit 2, within
    the test's own time limit, and no temporary left on the full disk."""
    out = tmp_path / "tiny"
    out.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1200k", "none",
                                            str(out)], capture_output=True).returncode != 0:
        pytest.skip("needs root to mount a small tmpfs")
    try:
        r = _run_bounded(_cli_argv("run", "traffic", "-w", SMOKE, "--set",
                                   "study.penetrations=[0.0]", "--set", "study.duration_s=900",
                                   "--set", "study.flows_vph=[2000]", "--workers", "1", "-q",
                                   "--out", str(out)), 400)
        assert r.returncode == ExitCode.INPUT, r.stderr
        line = one_line(r.stderr)
        assert "scenario f2000_p000_s1_human" in line and "No space left on device" in line, line
        assert not list(out.rglob("*.pipeline-tmp"))
    finally:
        subprocess.run(["umount", "-l", str(out)], capture_output=True)


def test_killed_driver_leaves_no_writer_behind(run_dir):
    """SIGKILL of the driver alone (not its group) while scenarios run; a second run with other
    settings takes the folder and finishes; afterwards no process of the first run is left and
    nothing it computed appears in the folder (its 900 s runs would replace the 150 s ones)."""
    long = _cli_argv("run", "traffic", "-w", SMOKE, "--set", "study.penetrations=[0.0]",
                     "--set", "study.duration_s=900", "--set", "study.flows_vph=[1500,1300]",
                     "--rerun-stale", "--workers", "2", "-q", "--out", str(run_dir))
    first = subprocess.Popen(long, start_new_session=True, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        assert _wait_for_scenario_processes(first.pid), "the first run started no scenario"
        time.sleep(1.0)
        first.send_signal(signal.SIGKILL)
        first.wait()
        second = _run_bounded(_cli_argv("run", "traffic", "-w", SMOKE, *BASE, "--set",
                                        "study.flows_vph=[1500,1300]", "--rerun-stale",
                                        "--workers", "2", "-q", "--out", str(run_dir)), 400)
        assert second.returncode == ExitCode.OK, second.stderr
        after_second = snapshot(run_dir)
        deadline = time.time() + 30
        while time.time() < deadline and _session_pids(first.pid):
            time.sleep(0.5)
        assert not _session_pids(first.pid), "processes of the killed run are still alive"
        assert snapshot(run_dir) == after_second
        for sid in store.list_partitions(run_dir, "trajectories"):
            fp = store.read_fingerprint(store.partition_path(run_dir, "trajectories", sid))
            assert fp.config["study.duration_s"] == 150.0, sid
    finally:
        for p in _session_pids(first.pid):
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _second_scenario(run_dir: Path, new_id: str) -> None:
    """A second scenario in the folder: SID's files under another id (same fingerprint)."""
    shutil.copytree(store.partition_dir(run_dir, "trajectories", SID),
                    store.partition_dir(run_dir, "trajectories", new_id))
    row = store.read_table(run_dir / "scenarios" / f"{SID}.parquet")
    row = row.set_column(0, "scenario_id", pa.array([new_id]))
    pq.write_table(row, run_dir / "scenarios" / f"{new_id}.parquet")


def test_quarantined_trajectory_is_never_already_done(run_dir, capsys):
    """After the traffic partition of a scenario is quarantined (and its energy not yet
    computed), the energy stage names it and the stage that recomputes it (exit 7), instead of
    writing a fleet table without it."""
    _second_scenario(run_dir, "f1300_p000_s1_human")
    shutil.rmtree(store.partition_dir(run_dir, "energy", SID))
    store.quarantine(store.partition_path(run_dir, "trajectories", SID), run_dir)
    before = snapshot(run_dir)
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.CORRUPT, err
    line = one_line(err)
    assert f"scenario_id={SID}" in line and "run the traffic stage" in line, line
    assert snapshot(run_dir) == before


def test_deleted_trajectory_is_never_already_done(run_dir, capsys):
    """A trajectory partition deleted by hand (recorded in the manifest and scenario rows)."""
    shutil.rmtree(store.partition_dir(run_dir, "trajectories", SID))
    before = snapshot(run_dir)
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.STALE, err
    line = one_line(err)
    assert "missing" in line and "run the traffic stage" in line, line
    assert snapshot(run_dir) == before


def test_trajectory_edited_in_place_is_caught(run_dir, capsys):
    """pyarrow keeps the schema metadata, so an in-place edit keeps the fingerprint; the content
    digest recorded at write time catches it (exit 5, nothing written), and the traffic stage
    with --rerun-stale recomputes exactly that partition."""
    path = store.partition_path(run_dir, "trajectories", SID)
    t = pq.read_table(path, partitioning=None)
    k = t.schema.get_field_index("speed_mps")
    pq.write_table(t.set_column(k, "speed_mps", pc.multiply(t["speed_mps"], 1.01)), path)
    assert store.read_fingerprint(path) is not None  # the footer kept it
    before = snapshot(run_dir)
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.STALE, err
    assert "changed after it was written" in one_line(err)
    assert snapshot(run_dir) == before
    code, err = run_cli(["run", "traffic", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.STALE and "changed after they were written" in one_line(err)


def _listener(banner: bytes | None):
    """A TCP listener that accepts and says nothing, or sends ``banner``; (port, closer)."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    conns = []

    def serve():
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            conns.append(c)
            if banner:
                c.sendall(banner)

    threading.Thread(target=serve, daemon=True).start()

    def close():
        srv.close()
        for c in conns:
            c.close()

    return srv.getsockname()[1], close


@pytest.mark.parametrize("banner", [None, b"HTTP/1.1 200 OK\r\nServer: demo\r\n\r\nhello\n"],
                         ids=["silent-listener", "http-banner"])
def test_scheduler_that_is_not_dask_fails_in_seconds(tmp_path, banner):
    port, close = _listener(banner)
    try:
        t0 = time.perf_counter()
        r = _run_bounded(_cli_argv("run", "study", "-w", SMOKE, "--scheduler",
                                   f"tcp://127.0.0.1:{port}", "--out", str(tmp_path / "o"),
                                   "-q"), 60)
        took = time.perf_counter() - t0
    finally:
        close()
    assert r.returncode == ExitCode.INPUT, r.stderr
    line = one_line(r.stderr)
    assert f"--scheduler tcp://127.0.0.1:{port}" in line, line
    assert ("says nothing" in line) if banner is None else ("not a dask scheduler" in line)
    assert took < 30, took
    assert not (tmp_path / "o").exists()


def test_sighup_stops_like_sigterm(run_dir):
    """A closed terminal (SIGHUP) stops the run like SIGTERM: exit 130, one line, finished work
    kept, no process left."""
    args = _cli_argv("run", "traffic", "-w", SMOKE, *BASE, "--set", "study.duration_s=900",
                     "--set", "study.flows_vph=[1500,1300]", "--rerun-stale", "--workers", "1",
                     "-q", "--out", str(run_dir))
    proc = subprocess.Popen(args, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_for_scenario_processes(proc.pid), "the run started no scenario"
        proc.send_signal(signal.SIGHUP)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == ExitCode.INTERRUPTED, err
        assert "interrupted" in one_line(err)
        deadline = time.time() + 20
        while time.time() < deadline and _session_pids(proc.pid):
            time.sleep(0.5)
        assert not _session_pids(proc.pid)
    finally:
        for p in _session_pids(proc.pid):
            os.kill(p, signal.SIGKILL)


def test_stale_scratch_of_dead_runs_is_removed(tmp_path):
    """Scratch folders of our local clusters: a dead run's is removed at start, a live one's
    (this process's) kept."""
    from pipeline import cluster

    dead = tmp_path / f"{cluster.SCRATCH_PREFIX}{2 ** 22 + 12345}-abc"
    live = tmp_path / f"{cluster.SCRATCH_PREFIX}{os.getpid()}-def"
    mine = tmp_path / "pipeline-dask-notapid"
    for d in (dead, live, mine):
        (d / "worker-x").mkdir(parents=True)
    assert cluster.remove_stale_scratch(tmp_path) == 1
    assert not dead.exists() and live.exists() and mine.exists()


def test_network_with_a_traffic_light_is_refused_at_load(tmp_path, capsys):
    """Signals: refused at load (the MPC does not see a red light as a stop line), one line
    naming the file and the junction, exit 2, nothing written."""
    from tests.integration.netfiles import routes, two_lane_net

    net = two_lane_net(tmp_path / "tl.net.xml")
    text = net.read_text().replace('<junction id="j1" type="priority"',
                                   '<junction id="j1" type="traffic_light"')
    text = text.replace("</net>", '    <tlLogic id="j1" type="static" programID="0" offset="0">\n'
                        '        <phase duration="30" state="G"/>\n'
                        '        <phase duration="30" state="r"/>\n    </tlLogic>\n</net>')
    net.write_text(text)
    rou = routes(tmp_path / "t.rou.xml", '    <flow id="f" from="a" to="b" begin="0" end="60" '
                                         'vehsPerHour="900"/>')
    wf = tmp_path / "t.toml"
    wf.write_text(f'[study]\nname = "t"\nduration_s = 60\n[road]\nnetwork = "{net}"\n'
                  f'routes = ["{rou}"]\nboundary_m = 50\n')
    before = snapshot(tmp_path)
    code, err = run_cli(["run", "traffic", "-w", str(wf), "--out", str(tmp_path / "o"), "-q"],
                        capsys)
    assert code == ExitCode.INPUT, err
    line = one_line(err)
    assert "tl.net.xml" in line and "j1" in line and "signals are not supported" in line, line
    assert snapshot(tmp_path) == before


HANGER = '''from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class hanger(Fmi2Slave):
    """Road-load-free test model whose doStep never returns above 50 km/h."""

    author = "test"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.v_ref = 0.0
        self.e_batt = 0.0
        self.register_variable(Real("v_ref", causality=Fmi2Causality.input))
        self.register_variable(Real("e_batt", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        while self.v_ref > 50.0:
            pass
        self.e_batt += 1e-4 * self.v_ref * step_size
        return True
'''


def test_declared_fmu_that_never_returns_gives_a_timeout_row(tmp_path):
    """energy.model_timeout_s: a declared FMU whose doStep hangs for one vehicle gives that
    vehicle a 'failed: ... model timeout' row (exit 3), the others are evaluated, and the stage
    ends within the test's limit."""
    (tmp_path / "hanger.py").write_text(HANGER)
    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", "hanger.py", "-d", "."],
                   check=True, capture_output=True, cwd=tmp_path)
    t = np.arange(0, 60.0, 0.1)
    pd.concat([pd.DataFrame({"vehicle_id": v, "time_s": t, "speed_mps": s})
               for v, s in (("slow_a", 8.0), ("slow_b", 9.0), ("fast_c", 20.0))]
              ).to_csv(tmp_path / "traces.csv", index=False)
    wf = tmp_path / "w.toml"
    wf.write_text(Path(SMOKE).read_text().replace(
        "[energy]\n", '[energy]\npowertrains = ["hanger"]\nmodel_timeout_s = 3\n')
        + '\n[powertrains.hanger]\nfmu = "hanger.fmu"\nspeed_input = "v_ref"\n'
          'speed_unit = "km/h"\nelectricity_output = "e_batt"\nelectricity_unit = "Wh"\n'
          'backward_model = true\n')
    out = tmp_path / "out"
    r = _run_bounded(_cli_argv("run", "energy", "-w", str(wf), "--trajectories",
                               str(tmp_path / "traces.csv"), "--workers", "1", "-q",
                               "--out", str(out)), 400, cwd=tmp_path)
    assert r.returncode == ExitCode.ROWS_FAILED, r.stderr
    e = store.read_dataset(out, "energy")
    rows = row_texts(e).set_axis(e["vehicle_id"])
    assert rows["fast_c"] == "failed: hanger model timeout (no result within 3 s)", rows
    # a backward model has no speed output: counted, but never plain ok (issue 21.8)
    assert rows["slow_a"] == rows["slow_b"] == "unchecked: trace not checked (backward model without a speed output)", rows


LIAR = '''from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class liar(Fmi2Slave):
    """Test model with three wrong outputs: Wh as kWh (huge), energy with the wrong sign, and a
    distance integrated from km/h as if it were m/s."""

    author = "test"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.v_ref = 0.0
        self.e_ok = self.e_huge = self.e_neg = self.d_kmh = 0.0
        for name in ("e_ok", "e_huge", "e_neg", "d_kmh"):
            self.register_variable(Real(name, causality=Fmi2Causality.output))
        self.register_variable(Real("v_ref", causality=Fmi2Causality.input))

    def do_step(self, current_time, step_size):
        p_kw = 0.5 * self.v_ref  # about 5 kW at 10 m/s
        self.e_ok += p_kw * step_size / 3600.0
        self.e_huge += 1000.0 * p_kw * step_size / 3600.0
        self.e_neg -= 50.0 * p_kw * step_size / 3600.0
        self.d_kmh += 3.6 * self.v_ref * step_size
        return True
'''


def test_implausible_declared_results_are_failed_rows(tmp_path):
    """Energy per km out of physical bounds (x1000, a large negative) and a distance that is not
    the trace's own integral give 'failed: <pt> implausible ...' rows (exit 3); an honest output
    of the same FMU is ok."""
    (tmp_path / "liar.py").write_text(LIAR)
    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", "liar.py", "-d", "."],
                   check=True, capture_output=True, cwd=tmp_path)
    t = np.arange(0, 60.0, 0.1)
    pd.DataFrame({"vehicle_id": "v", "time_s": t, "speed_mps": 10.0}).to_csv(
        tmp_path / "trace.csv", index=False)
    tables = ""
    for name, output, extra in (("honest", "e_ok", ""), ("huge", "e_huge", ""),
                                ("negative", "e_neg", ""),
                                ("longer", "e_ok", 'distance_output = "d_kmh"\n')):
        tables += (f'\n[powertrains.{name}]\nfmu = "liar.fmu"\nspeed_input = "v_ref"\n'
                   f'speed_unit = "m/s"\nelectricity_output = "{output}"\n'
                   f'electricity_unit = "kWh"\nbackward_model = true\n{extra}')
    wf = tmp_path / "w.toml"
    wf.write_text(Path(SMOKE).read_text().replace(
        "[energy]\n", '[energy]\npowertrains = ["honest", "huge", "negative", "longer"]\n')
        + tables)
    out = tmp_path / "out"
    r = _run_bounded(_cli_argv("run", "energy", "-w", str(wf), "--trajectories",
                               str(tmp_path / "trace.csv"), "--workers", "1", "-q",
                               "--out", str(out)), 400, cwd=tmp_path)
    assert r.returncode == ExitCode.ROWS_FAILED, r.stderr
    e = store.read_dataset(out, "energy")
    rows = row_texts(e).set_axis(e["powertrain"])
    assert rows["honest"] == "unchecked: trace not checked (backward model without a speed output)", rows
    assert rows["huge"].startswith("failed: huge implausible energy:"), rows
    assert rows["negative"].startswith("failed: negative implausible energy:"), rows
    assert rows["longer"].startswith("failed: longer implausible distance:"), rows


@pytest.mark.parametrize("manifest", ['{"partitions": []}', '{"partitions": {"x": 5}}', '[1, 2]',
                                      '{"checksums": {"a": 1}}'],
                         ids=["partitions-list", "entry-number", "array", "checksum-number"])
def test_manifest_of_the_wrong_shape_is_moved_aside(run_dir, capsys, manifest):
    """Valid JSON of another shape is as unusable as invalid JSON: moved to quarantine with a
    warning, rebuilt from the partitions' fingerprints; the run goes on (exit 0)."""
    (run_dir / "manifest.json").write_text(manifest)
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    assert "not a valid manifest" in err and "Traceback" not in err
    assert list((run_dir / "quarantine").glob("manifest.json.*"))
    m = store.read_json(run_dir / "manifest.json")
    assert f"energy/scenario_id={SID}" in m["partitions"]


def test_damaged_scenario_table_under_report_is_quarantined(run_dir, capsys):
    path = run_dir / "scenarios.parquet"
    data = bytearray(path.read_bytes())
    data[len(data) // 2:len(data) // 2 + 64] = b"\0" * 64
    path.write_bytes(bytes(data))
    code, err = run_cli(["report", "--out", str(run_dir)], capsys)
    assert code == ExitCode.CORRUPT, err
    line = one_line(err)
    assert "scenarios.parquet: corrupt Parquet file" in line and "pipeline run traffic" in line
    assert not path.exists() and list((run_dir / "quarantine").glob("scenarios.parquet.*"))


def test_a_users_file_in_a_dataset_folder_is_left_alone(run_dir, capsys):
    (run_dir / "energy" / "mine.txt").write_text("my notes")
    (run_dir / "trajectories" / "notes.csv").write_text("a,b\n1,2\n")
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                        capsys)
    assert code == ExitCode.OK, err
    assert "Traceback" not in err
    assert (run_dir / "energy" / "mine.txt").read_text() == "my notes"
    code, err = run_cli(["report", "--out", str(run_dir)], capsys)
    assert code == ExitCode.OK, err


def test_refused_trace_import_leaves_no_folder(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_mps\n0,1\n0.1,nan\n0.2,1\n")
    out = tmp_path / "new"
    code, err = run_cli(["run", "energy", "-w", SMOKE, "--trajectories", str(bad),
                         "--out", str(out), "-q"], capsys)
    assert code == ExitCode.INPUT, err
    one_line(err)
    assert not out.exists()


def test_failing_energy_chunk_prints_one_line_and_no_worker_traceback(run_dir):
    """A chunk that fails on every retry (here: a model class that cannot be imported) stops the
    stage with one line; the workers' 'Compute Failed' tracebacks are not printed."""
    code = ("import sys; from pipeline.cli import _report_error; "
            "from pipeline.workflow import load_workflow; from pipeline.energy.stage import "
            "run_energy\n"
            "wf = load_workflow(sys.argv[1], ['study.penetrations=[0.0]', 'study.duration_s=150'])\n"
            "try:\n    run_energy(wf, sys.argv[2], workers=1, progress=False, "
            "runner='no_such_module:Model', rerun_stale=True)\n"
            "except Exception as e:\n    sys.exit(_report_error(e, False))")
    r = _run_bounded([sys.executable, "-c", code, SMOKE, str(run_dir)], 300)
    assert r.returncode == ExitCode.INTERNAL, r.stderr
    line = one_line(r.stderr)
    assert f"energy: scenario {SID}" in line and "ModuleNotFoundError" in line, line


def test_nothing_left_in_the_temp_folder_even_after_a_kill(run_dir):
    """The local cluster's scratch space (dask's, FMU extractions, SUMO inputs) is removed at the
    end of a run, and a killed run's is removed by the next run's start."""
    tmp = run_dir.parent / "tmp"
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp))
    shutil.rmtree(store.partition_dir(run_dir, "energy", SID))
    args = _cli_argv("run", "energy", "-w", SMOKE, *BASE, "--workers", "1", "-q",
                     "--out", str(run_dir))
    r = _run_bounded(args, 300, env=env)
    assert r.returncode == ExitCode.OK, r.stderr
    assert sorted(os.listdir(tmp)) == []
    shutil.rmtree(store.partition_dir(run_dir, "energy", SID))
    killed = subprocess.Popen(args, env=env, start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        # Kill as soon as a worker runs and the scratch space exists: on a quiet machine the
        # one-scenario energy run ends within about 2 s of its workers starting.
        while time.time() < deadline and not (os.listdir(tmp) and any(
                b"multiprocessing" in Path(f"/proc/{p}/cmdline").read_bytes()
                for p in _session_pids(killed.pid) if Path(f"/proc/{p}").exists())):
            time.sleep(0.05)
        killed.send_signal(signal.SIGKILL)
        killed.wait()
        deadline = time.time() + 30
        while time.time() < deadline and _session_pids(killed.pid):
            time.sleep(0.5)
    finally:
        for p in _session_pids(killed.pid):
            os.kill(p, signal.SIGKILL)
    assert os.listdir(tmp), "the kill came after the run had cleaned up"
    r = _run_bounded(args, 300, env=env)
    assert r.returncode == ExitCode.OK, r.stderr
    assert sorted(os.listdir(tmp)) == []


def test_a_window_without_one_evaluable_vehicle_is_a_failed_row(tmp_path, capsys):
    """Issue 21.3: 110 s passes the load check (one traverse at the limit is 107.8 s) but no
    vehicle of this run traverses in it; that was 0 ok rows, every report cell '-' and exit 0."""
    out = tmp_path / "short"
    code, err = run_cli(["run", "study", "-w", SMOKE, "--set", "study.penetrations=[0.0]",
                         "--set", "study.duration_s=110", "--set", 'energy.powertrains=["ev"]',
                         "--out", str(out), "--workers", "1", "-q"], capsys)
    assert code == ExitCode.ROWS_FAILED, err
    assert re.search(r"f1500_p000_s1_human ev: no vehicle could be evaluated: (\d+) of \1 "
                     r"excluded \(partial traverse\)", err), err
    fleet = pd.read_parquet(out / "fleet.parquet")
    assert list(fleet["status"]) == ["failed"]


# ---- issue 24 leftovers: one-off evaluation and FMU loading -----------------------------------

BREAKER = '''from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class breaker(Fmi2Slave):
    """Test model that raises inside doStep above 15 m/s (a model bug, not a timeout)."""

    author = "test"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.v_ref = 0.0
        self.e_batt = 0.0
        self.register_variable(Real("v_ref", causality=Fmi2Causality.input))
        self.register_variable(Real("e_batt", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        if self.v_ref > 15.0:
            raise RuntimeError("motor map lookup out of range")
        self.e_batt += 1e-4 * self.v_ref * step_size
        return True
'''


def _declared_backward(tmp: Path, name: str, source: str, cls: str) -> Path:
    """A pythonfmu FMU built from ``source`` and a workflow declaring it as ``name``
    (backward model: no speed output)."""
    (tmp / f"{cls}.py").write_text(source)
    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", f"{cls}.py", "-d", "."],
                   check=True, capture_output=True, cwd=tmp)
    out = "e_ok" if cls == "liar" else "e_batt"
    wf = tmp / f"{name}.toml"
    wf.write_text(f'[energy]\npowertrains = ["{name}"]\n\n[powertrains.{name}]\n'
                  f'fmu = "{cls}.fmu"\nspeed_input = "v_ref"\nspeed_unit = "m/s"\n'
                  f'electricity_output = "{out}"\nelectricity_unit = "kWh"\n'
                  f'backward_model = true\n')
    return wf


def test_a_kmh_city_trace_without_positions_is_a_failed_row(tmp_path, data_dir):
    """Issue 24.6: the first 250 s of UDDS (a city trace, 91 km/h at most) written in km/h into
    the m/s column, no position column, through a declared backward model (which measures no
    trace error): 'ok: trace not checked' before; now the trace's kinetic power fails it."""
    from pipeline.energy.sources import read_traces

    wf = _declared_backward(tmp_path, "honest", LIAR, "liar")
    (tr,), _ = read_traces(data_dir / "udds.csv", 0.1)
    keep = tr.time_s < 250.0
    path = tmp_path / "city_kmh.csv"
    pd.DataFrame({"time_s": tr.time_s[keep], "speed_mps": tr.speed_mps[keep] * 3.6}).to_csv(
        path, index=False)
    r = _run_bounded(_cli_argv("energy", "cycle", str(path), "-p", "honest", "-w", str(wf)),
                     300, cwd=tmp_path)
    assert r.returncode == ExitCode.ROWS_FAILED, r.stdout + r.stderr
    assert re.search(r"failed: kinetic power 2\d\d(\.\d)? W/kg above 100 W/kg at t=\d+\.\d s",
                     r.stdout), r.stdout
    # the same trace in m/s is a trace of a car
    pd.DataFrame({"time_s": tr.time_s[keep], "speed_mps": tr.speed_mps[keep]}).to_csv(
        path, index=False)
    r = _run_bounded(_cli_argv("energy", "cycle", str(path), "-p", "honest", "-w", str(wf)),
                     300, cwd=tmp_path)
    assert r.returncode == ExitCode.OK, r.stdout + r.stderr


def test_a_model_error_in_energy_cycle_is_a_failed_row(tmp_path):
    """Issue 24.7: a declared FMU raising inside doStep under `pipeline energy cycle` is that
    vehicle's failed row (exit 3, one status line), not a crash of the pipeline; the next
    vehicle is evaluated by a fresh instance."""
    wf = _declared_backward(tmp_path, "breaker", BREAKER, "breaker")
    t = np.arange(0, 60.0, 0.1)
    pd.concat([pd.DataFrame({"vehicle_id": v, "time_s": t, "speed_mps": np.minimum(0.5 * t, top)})
               for v, top in (("fast", 20.0), ("slow", 10.0))]).to_csv(
        tmp_path / "two.csv", index=False)
    r = _run_bounded(_cli_argv("energy", "cycle", "two.csv", "-p", "breaker", "-w", str(wf)),
                     300, cwd=tmp_path)
    assert r.returncode == ExitCode.ROWS_FAILED, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Segmentation" not in r.stderr, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("  fast: ")]
    assert len(lines) == 1 and "failed: breaker model error: " in lines[0], r.stdout
    assert "motor map lookup out of range" in lines[0] or "status" in lines[0], lines
    assert re.search(r"^slow +unchecked ", r.stdout, re.M), r.stdout


FMI1_DESCRIPTION = '''<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="1.0" modelName="old" modelIdentifier="old"
    guid="{8c4e810f-3df3-4a00-8276-176fa3c9f000}">
  <ModelVariables>
    <ScalarVariable name="v_ref" valueReference="0" causality="input"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="e_batt" valueReference="1" causality="output"><Real/></ScalarVariable>
  </ModelVariables>
  <Implementation><CoSimulation_StandAlone><Capabilities/></CoSimulation_StandAlone></Implementation>
</fmiModelDescription>
'''


@pytest.mark.parametrize("command", ["cycle", "run"])
def test_an_fmi1_fmu_is_refused_at_load(tmp_path, capsys, command):
    """Issue 24.7: an FMI 1.0 FMU (only its model description: the refusal must come before
    any binary is needed) gave fmpy's "int() argument must be ..."; now one line naming the
    file and what is required, exit 2, nothing written."""
    import zipfile

    with zipfile.ZipFile(tmp_path / "old.fmu", "w") as zf:
        zf.writestr("modelDescription.xml", FMI1_DESCRIPTION)
    wf = tmp_path / "w.toml"
    wf.write_text('[energy]\npowertrains = ["old"]\n\n[powertrains.old]\nfmu = "old.fmu"\n'
                  'speed_input = "v_ref"\nspeed_unit = "m/s"\nelectricity_output = "e_batt"\n'
                  'electricity_unit = "kWh"\nbackward_model = true\n')
    trace = tmp_path / "t.csv"
    pd.DataFrame({"time_s": np.arange(0, 60, 0.1), "speed_mps": 10.0}).to_csv(trace, index=False)
    out = tmp_path / "out"
    argv = (["energy", "cycle", str(trace), "-p", "old", "-w", str(wf)] if command == "cycle"
            else ["run", "energy", "-w", str(wf), "--trajectories", str(trace), "--out", str(out),
                  "-q"])
    code, err = run_cli(argv, capsys)
    assert code == ExitCode.INPUT, err
    line = one_line(err)
    assert "old.fmu is an FMI 1.0 FMU" in line and "FMI 2.0 or 3.0 co-simulation" in line, line
    assert "int()" not in line
    assert not out.exists()


# ---- issue 21.5: outputs of an older version -------------------------------------------------

#: The energy layout before issue 21.5: the whole status text in ``status``, no reason/detail.
OLD_ENERGY_COLUMNS = [n for n in schema_mod.ENERGY.names if n not in ("reason", "detail")]


def test_old_format_energy_is_refused_with_what_to_do_then_recomputed(run_dir, capsys):
    """An energy partition in the old layout (status 'failed: ...' text, no reason / detail
    column, its fingerprint kept): `report` and `run energy` refuse it with one line naming the
    file and the command (exit 5, nothing written); `--rerun-stale` rewrites it."""
    path = store.partition_path(run_dir, "energy", SID)
    fp = store.read_fingerprint(path)
    new = store.read_table(path, partitioning=None).to_pandas()
    old = new[OLD_ENERGY_COLUMNS[1:]].copy()  # (scenario_id is the partition's folder name)
    old["status"] = row_texts(new)
    old.loc[0, "status"] = "failed: NaN in speed_mps (3 of 1500 samples)"
    old_schema = pa.schema([pa.field(n, schema_mod.ENERGY.field(n).type)
                            for n in OLD_ENERGY_COLUMNS[1:]])
    store.write_table_atomic(pa.Table.from_pandas(old, schema=old_schema, preserve_index=False),
                             path, fp)
    before = snapshot(run_dir)
    for argv in (["report", "--out", str(run_dir)],
                 ["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"]):
        code, err = run_cli(argv, capsys)
        assert code == ExitCode.STALE, (argv, err)
        line = one_line(err)
        assert f"{path}: written by an older version of the pipeline (no column reason, " \
               f"detail" in line and "pipeline run energy --rerun-stale" in line, line
        assert snapshot(run_dir) == before
    code, err = run_cli(["run", "energy", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q",
                         "--rerun-stale"], capsys)
    assert code == ExitCode.OK, err
    again = store.read_table(path, partitioning=None).to_pandas()
    pd.testing.assert_frame_equal(again, new)
    code, err = run_cli(["report", "--out", str(run_dir)], capsys)
    assert code == ExitCode.OK, err


def test_every_stored_field_carries_unit_and_description(run_dir):
    """Issue 21.5: a query tool finds unit and meaning in each file's own schema, and missing
    values are nulls, not empty strings."""
    files = [store.partition_path(run_dir, "trajectories", SID),
             store.partition_path(run_dir, "energy", SID), run_dir / "scenarios.parquet",
             run_dir / "fleet.parquet"]
    for f in files:
        sch = pq.read_schema(f)
        for field in sch:
            if field.name == "scenario_id" and "scenario_id=" in str(f):
                continue
            meta = field.metadata or {}
            assert meta.get(b"unit") and meta.get(b"description"), (f, field.name)
    energy = pq.read_schema(files[1])
    assert energy.field("status").metadata[b"values"] == b"ok | unchecked | excluded | failed"
    traj = pq.read_table(files[0], columns=["leader_id", "qp_status", "mpc_mode"])
    for col in traj.columns:
        assert "" not in col.to_pylist()  # no leader / no MPC: null
    assert traj.column("leader_id").null_count > 0
    fleet = pq.read_table(files[3]).to_pandas()
    assert fleet["reason"].isna().all() and (fleet["status"] == "ok").all()
    en = pq.read_table(files[1]).to_pandas()
    ok = en["status"] == "ok"
    assert en.loc[ok, ["reason", "detail"]].isna().all().all()
    assert en.loc[~ok, "reason"].isin(list(__import__("pipeline.energy.status", fromlist=["x"])
                                           .REASON_LABELS)).all()


def test_an_energy_column_change_does_not_make_trajectories_stale(run_dir, capsys, monkeypatch):
    """The traffic fingerprint hashes the trajectory/scenario layouts, not schema.py: another
    energy column leaves stored trajectories valid (it was exit 5 for every schema.py edit)."""
    from pipeline import provenance

    traffic = provenance.code_version("traffic")
    energy = provenance.code_version("energy")
    extra = schema_mod.ENERGY.append(pa.field("new_kwh", pa.float64(),
                                              metadata={b"unit": b"kWh", b"description": b"x"}))
    monkeypatch.setattr(schema_mod, "ENERGY", extra)
    provenance.layout_hash.cache_clear()
    try:
        assert provenance.code_version("traffic") == traffic
        assert provenance.code_version("energy") != energy
        code, err = run_cli(["run", "traffic", "-w", SMOKE, *BASE, "--out", str(run_dir), "-q"],
                            capsys)
        assert code == ExitCode.OK, err
        # what the trajectories are written in does count
        monkeypatch.setattr(schema_mod, "TRAJECTORY", schema_mod.TRAJECTORY.append(
            pa.field("new_m", pa.float64(), metadata={b"unit": b"m", b"description": b"x"})))
        provenance.layout_hash.cache_clear()
        assert provenance.code_version("traffic") != traffic
        assert not any("schema.py" in src for srcs in provenance.STAGE_SOURCES.values()
                       for src in srcs)
    finally:
        monkeypatch.undo()
        provenance.layout_hash.cache_clear()
