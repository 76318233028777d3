"""What the platoon probes share: tests/integration/test_waves.py's real-SUMO platoon with the
model's draws of one seed. The probes quote the platoon at the test's own settings (own-speed
share 1, ``test_waves.W99_SHARE_1``); KEY=VALUE overrides from the command line come after
them, so they win."""
import pathlib
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[2]  # the repository
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "integration"))
import test_waves as tw  # noqa: E402

OVERRIDES = [*tw.W99_SHARE_1, *sys.argv[1:]]


def run(seed: int, model: str = "w99", overrides: list[str] = OVERRIDES):
    """(time_s, position_m, speed_mps) of the platoon under the draws of ``seed``."""
    tw.SEED = seed
    return tw._platoon(pathlib.Path(tempfile.mkdtemp()), model, overrides)
