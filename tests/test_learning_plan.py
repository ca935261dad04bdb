"""`benchmarks/learning.py` going on where it stopped: reuse, resume, train, or refuse, never overwrite."""

from __future__ import annotations

import json
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))

import learning  # noqa: E402

from stmax_mjx import config  # noqa: E402


def _cfg(steps: int = 4096) -> config.Config:
    return config.load("cartpole-balance", overrides=[f"train.total_env_steps={steps}"], preset="cpu")


def _run_dir(tmp_path: pathlib.Path, cfg: config.Config, *, metrics: bool = False, ckpt: bool = False,
             summary: bool = False) -> pathlib.Path:
    d = tmp_path / learning.run_name(cfg)
    d.mkdir()
    (d / "config.yaml").write_text(config.dump(cfg))
    if metrics:
        (d / "metrics.jsonl").write_text(json.dumps({"kind": "train", "iteration": 10, "env_steps": 1,
                                                     "time": 1.0, "sps": 1.0}) + "\n")
    if ckpt:
        (d / "checkpoints").mkdir()
        (d / "checkpoints" / "ckpt_00000010.msgpack").write_bytes(b"")
    if summary:
        (d / "summary.json").write_text("{}")
    return d


def test_plan_goes_on_where_the_run_stopped(tmp_path):
    cfg = _cfg()
    d = tmp_path / learning.run_name(cfg)
    assert learning.plan(cfg, d, force=False) == "train"  # new
    d.mkdir()
    assert learning.plan(cfg, d, force=False) == "train"  # empty
    d.rmdir()
    d = _run_dir(tmp_path, cfg)  # config written, killed before its first iteration
    assert learning.plan(cfg, d, force=False) == "train"
    (d / "metrics.jsonl").write_text("")
    assert learning.plan(cfg, d, force=False) == "train"
    (d / "checkpoints").mkdir()
    assert learning.plan(_cfg(steps=8192), d, force=False) == "train"  # another config, nothing measured
    (d / "config.yaml").write_text("not: [a config")
    assert learning.plan(cfg, d, force=False) == "train"  # an unreadable config, nothing measured


def test_plan_keeps_what_it_does_not_know(tmp_path):
    """A folder of the run's name holding anything beyond a run's first files is not trained over."""
    cfg = _cfg()
    d = _run_dir(tmp_path, cfg)
    (d / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="another config"):
        learning.plan(_cfg(steps=8192), d, force=False)
    (d / "notes.txt").unlink()
    (d / "metrics.jsonl").write_text("{not json\n")
    with pytest.raises(ValueError, match="another config"):
        learning.plan(_cfg(steps=8192), d, force=False)


@pytest.mark.parametrize("kind,expect", [
    (dict(metrics=True, ckpt=True), "resume"),
    (dict(metrics=True, ckpt=True, summary=True), "reuse"),
])
def test_plan_resumes_or_reuses_the_same_config(tmp_path, kind, expect):
    cfg = _cfg()
    d = _run_dir(tmp_path, cfg, **kind)
    assert learning.plan(cfg, d, force=False) == expect
    assert learning.plan(cfg, d, force=True) == "train"


def test_plan_refuses_what_would_lose_results(tmp_path):
    cfg = _cfg()
    d = _run_dir(tmp_path, cfg, metrics=True)
    with pytest.raises(ValueError, match="cut short before its first checkpoint"):
        learning.plan(cfg, d, force=False)
    assert learning.plan(cfg, d, force=False, restart_cut=True) == "train"  # it cannot resume
    with pytest.raises(ValueError, match="another config"):
        learning.plan(_cfg(steps=8192), d, force=False)
    with pytest.raises(ValueError, match="another config"):
        learning.plan(_cfg(steps=8192), d, force=False, restart_cut=True)
    (d / "config.yaml").write_text("not: [a config")
    with pytest.raises(ValueError, match="not a readable run"):
        learning.plan(cfg, d, force=False)
    assert learning.plan(cfg, d, force=True) == "train"


def test_main_checks_every_run_directory_before_training(tmp_path, capsys):
    """A complete depth-0 run of another config stops the command before depth 0 or 1 trains."""
    old = config.load("cartpole-balance", overrides=["train.num_seeds=2", "train.total_env_steps=8192"],
                      preset="cpu")
    d = _run_dir(tmp_path, old, metrics=True, ckpt=True, summary=True)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    with pytest.raises(SystemExit):
        learning.main(["cartpole-balance", "--depths", "0,1", "--seeds", "2", "--steps", "4096",
                       "--preset", "cpu", "--out", str(tmp_path)])
    assert f"{d} holds a run with another config" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def _eval_rows(d: pathlib.Path, rows: list[tuple[int, float, float, list[float]]], task_steps: bool):
    lines = []
    for i, (env, t, _, per_seed) in enumerate(rows, start=1):
        r = {"kind": "eval", "mode": "mean", "iteration": i, "env_steps": env, "time": t,
             "per_seed_mean": per_seed}
        if task_steps:
            r["task_steps"] = env * 24
        lines.append(json.dumps(r))
    (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("logged", [True, False])
def test_budgets_in_env_steps_task_steps_and_seconds(tmp_path, logged):
    """A depth-2 [8, 2] run: 24 task steps per env step, logged or (older runs) computed from its
    config; each view picks the last evaluation within its budget, none where the run ended before."""
    cfg = config.load("cartpole-balance", overrides=["tree.depth=2", "tree.branching=[8,2]"],
                      preset="cpu")
    d = _run_dir(tmp_path, cfg)
    _eval_rows(d, [(1000, 10.0, 0, [1.0, 3.0]), (2000, 30.0, 0, [5.0, 7.0]),
                   (3000, 50.0, 0, [9.0, 11.0])], logged)
    c = learning.curve(d)
    assert c["task_steps"] == [24_000, 48_000, 72_000]
    assert learning.at_budget(c, 2500, "env_steps") == (6.0, 1.0)
    assert learning.at_budget(c, 50_000, "task_steps") == (6.0, 1.0)
    assert learning.at_budget(c, 10.0, "time") == (2.0, 1.0)
    assert learning.at_budget(c, 80_000, "task_steps") is None  # the run ended before
    assert learning.at_budget(c, 500, "env_steps") is None  # no evaluation that early
