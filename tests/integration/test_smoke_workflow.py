"""The smoke workflow end to end through the CLI: traffic -> energy -> report."""

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from pipeline import store

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]


def test_smoke_study_end_to_end(tmp_path):
    out = tmp_path / "smoke"
    cmd = [sys.executable, "-m", "pipeline.cli", "run", "study", "-w",
           str(ROOT / "workflows" / "smoke.toml"), "--out", str(out), "--workers", "2", "-q"]
    subprocess.run(cmd, check=True, cwd=ROOT, timeout=900)
    scen = pd.read_parquet(out / "scenarios.parquet")
    assert set(scen["penetration"]) == {0.0, 0.5}
    assert (scen["collisions"] == 0).all()
    traj = store.read_dataset(out, "trajectories", columns=["scenario_id", "vehicle_id", "driver",
                                                            "qp_status"])
    cav = traj[traj["driver"] == "cav"]
    assert len(cav) and (cav["qp_status"] != "").all()
    energy = store.read_dataset(out, "energy")
    vehicles = traj.drop_duplicates(["scenario_id", "vehicle_id"])
    # every vehicle, every powertrain: nothing dropped, nothing duplicated
    assert len(energy) == 3 * len(vehicles)
    assert not energy.duplicated(["scenario_id", "vehicle_id", "powertrain"]).any()
    ok = energy[energy["status"] == "ok"]
    assert len(ok) > 0
    cv = ok[ok["powertrain"] == "cv"]["fuel_l_per_100km"]
    assert cv.between(2.0, 20.0).all()
    assert (out / "fleet.parquet").exists()
    assert (out / "report" / "index.md").exists()
    norm = pd.read_parquet(out / "normalisation.parquet") if (out / "normalisation.parquet").exists() else None
    if norm is not None:
        assert len(norm) == len(scen)
