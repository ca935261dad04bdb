"""``stmax tasks``: JSON output matches each task's ``describe()``; the table has a row per task."""

from __future__ import annotations

import json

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
