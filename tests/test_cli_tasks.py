"""``stmax tasks``: JSON output matches each task's ``describe()``; the table has a row per task;
it lists without building any model. Every subcommand's --help renders."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

import tasks
from stmax_mjx import cli, runtime


def test_tasks_json(capsys):
    assert cli.main(["tasks", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == tasks.names()
    for row in rows:
        assert row == tasks.load(row["name"]).describe()


def test_tasks_table(capsys):
    assert cli.main(["tasks"]) == 0
    lines = capsys.readouterr().out.splitlines()
    header, rule, rows = lines[0], lines[1], lines[2:]
    assert header.split() == ["task", "obs", "act", "control", "dt", "substeps", "episode"]
    assert set(rule) == {"-"}
    assert len(rows) == len(tasks.names())
    for line, name in zip(rows, tasks.names(), strict=True):
        fields = line.split()
        d = tasks.load(name).describe()
        assert fields[0] == name
        assert [int(fields[1]), int(fields[2])] == [d["obs_size"], d["action_size"]]
        assert float(fields[3]) == pytest.approx(d["control_timestep"], rel=1e-3)
        assert [int(fields[4]), int(fields[5])] == [d["n_substeps"], d["episode_length"]]


def test_headless_gl_default_only_where_egl_loads(monkeypatch):
    """MUJOCO_GL=egl without libEGL would break `import mujoco` itself (seen on a GPU server)."""
    import ctypes
    import os

    def missing(name, *args, **kwargs):
        raise OSError(f"{name}: cannot open shared object file")

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(ctypes, "CDLL", missing)
    runtime.default_headless_gl()
    assert "MUJOCO_GL" not in os.environ
    monkeypatch.setattr(ctypes, "CDLL", lambda name, *args, **kwargs: object())
    runtime.default_headless_gl()
    assert os.environ["MUJOCO_GL"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")  # a user's choice is kept
    runtime.default_headless_gl()
    assert os.environ["MUJOCO_GL"] == "osmesa"


def test_tasks_lists_without_building_a_model():
    """A fresh process: `stmax tasks` imports neither JAX nor MuJoCo (so builds no MJX model) and
    ends well within 3 s (6 s: a loaded CI box)."""
    code = ("import sys, json; from stmax_mjx import cli; rc = cli.main(['tasks', '--json']); "
            "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'mujoco'))),"
            " file=sys.stderr); sys.exit(rc)")
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    seconds = time.perf_counter() - t0
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stderr.strip().splitlines()[-1]) == []  # no jax, no mujoco, no mujoco.mjx
    assert [r["name"] for r in json.loads(done.stdout)] == tasks.names()
    assert seconds < 6.0, f"stmax tasks took {seconds:.1f} s"


def test_tasks_describe_is_the_built_tasks():
    """The static table against one built task here (test_tasks_json checks every one through
    the CLI); an unknown name is the loader's error."""
    assert tasks.describe("walker-walk") == tasks.load("walker-walk").describe()
    with pytest.raises(tasks.UnknownTaskError, match="unknown task"):
        tasks.describe("cartpole-flip")


def _subcommands() -> list[str]:
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    return sorted(sub.choices)


@pytest.mark.parametrize("command", [None, *_subcommands()])
def test_every_help_renders(command, capsys):
    """--help exits 0 and shows no RST (````) and no unformatted ``%%``."""
    argv = ["--help"] if command is None else [command, "--help"]
    with pytest.raises(SystemExit) as e:
        cli.build_parser().parse_args(argv)
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: stmax")
    assert "``" not in text and "%%" not in text, text


def test_python_dash_m_is_the_stmax_program():
    """``python -m stmax_mjx`` runs the CLI: its output and its usage errors are the program's."""
    done = subprocess.run([sys.executable, "-m", "stmax_mjx", "tasks", "--json"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert [r["name"] for r in json.loads(done.stdout)] == tasks.names()
    bad = subprocess.run([sys.executable, "-m", "stmax_mjx", "no-such-command"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "invalid choice: 'no-such-command'" in bad.stderr
