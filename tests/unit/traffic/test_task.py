"""What a traffic task carries to a worker that cannot see the driver's disk."""

import dataclasses

import pytest

from pipeline.errors import InputError
from pipeline.traffic import task
from pipeline.workflow import load_workflow

SRC = '''
class Keep:
    def __init__(self, a_mps2=0.0):
        self.a = a_mps2

    def step(self, time_s, ego, leader, desired_speed_mps):
        return self.a
'''


def _wf(tmp_path, controllers='["keep"]'):
    (tmp_path / "ctl.py").write_text(SRC)
    path = tmp_path / "w.toml"
    path.write_text(f'[study]\ncav_controllers = {controllers}\n'
                    '[controllers.keep]\nclass = "ctl.py:Keep"\n')
    return load_workflow(path)


def test_a_declared_controller_file_is_shipped_and_localised(tmp_path):
    wf = _wf(tmp_path)
    files = task.shipped_files(wf)
    assert [f.path for f in files] == [str(tmp_path / "ctl.py")]
    assert files[0].sha256 == wf.controllers["keep"].source_sha256
    local = task._localise(wf, files, tmp_path / "worker")
    moved = local.controllers["keep"].file
    assert moved != wf.controllers["keep"].file and moved.startswith(str(tmp_path / "worker"))
    assert open(moved).read() == SRC
    assert dataclasses.replace(local.controllers["keep"], file="") == \
        dataclasses.replace(wf.controllers["keep"], file="")  # nothing else changes


def test_a_controller_the_grid_does_not_run_is_not_shipped(tmp_path):
    assert task.shipped_files(_wf(tmp_path, '["mpc"]')) == ()


def test_a_controller_file_edited_after_loading_is_refused(tmp_path):
    wf = _wf(tmp_path)
    (tmp_path / "ctl.py").write_text(SRC + "\n# edited\n")
    with pytest.raises(InputError, match=r"ctl.py: \[controllers.keep\] changed since"):
        task.shipped_files(wf)
