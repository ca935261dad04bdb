"""The speed benchmarks refuse to overwrite an existing ``--out`` JSON unless ``--force`` is given, and
refuse it before any measurement starts (the file is left byte for byte as it was)."""

from __future__ import annotations

import importlib
import pathlib
import subprocess
import sys

import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

# imported in this process: none of them changes its JAX or GL set-up before the check
IN_PROCESS = ("env_throughput", "model_edits", "scaling", "train_speed", "tree_throughput")
# these set MUJOCO_GL before importing dm-control: run apart so that this process keeps its own
SUBPROCESS = ("episode_divergence", "gym_check_env")
OLD = '{"rows": ["earlier results"]}\n'


@pytest.mark.parametrize("name", IN_PROCESS)
def test_existing_out_is_refused(name, tmp_path, capsys):
    out = tmp_path / "old.json"
    out.write_text(OLD)
    module = importlib.import_module(name)
    with pytest.raises(SystemExit) as e:
        module.main(["--out", str(out)])
    assert "exists: pass --force" in str(e.value) and str(out) in str(e.value)
    assert out.read_text() == OLD
    assert "device:" not in capsys.readouterr().out  # nothing was started


def test_existing_out_is_refused_by_the_dm_control_benchmarks(tmp_path):
    out = tmp_path / "old.json"
    out.write_text(OLD)
    args = {"episode_divergence": ["--tasks", "cartpole-swingup"], "gym_check_env": ["--no-render"]}
    procs = {n: subprocess.Popen([sys.executable, str(BENCH / f"{n}.py"), *args[n], "--out", str(out)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for n in SUBPROCESS}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode != 0, (name, stdout)
        assert "exists: pass --force" in stderr, (name, stderr[-2000:])
    assert out.read_text() == OLD
