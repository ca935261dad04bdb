"""The studies' statistics: `benchmarks/lookahead.py`'s IQM and `benchmarks/compute_study.py`'s
comparison at equal env steps and equal task steps, on synthetic run directories (no training)."""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np
import pytest
from scipy import stats

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))

import compute_study  # noqa: E402
import lookahead  # noqa: E402
import report  # noqa: E402

from stmax_mjx import config, runs  # noqa: E402


@pytest.mark.parametrize("n", [4, 8, 16, 40])
def test_iqm_is_the_25_percent_trimmed_mean(n):
    x = np.random.default_rng(n).normal(size=n) ** 3
    np.testing.assert_allclose(lookahead.iqm(x), stats.trim_mean(x, 0.25), rtol=1e-12)


def _fake_arm(out: pathlib.Path, task: str, arm: str, finals: np.ndarray, evals: int = 4):
    """A run directory of ``arm`` whose deterministic evaluations rise linearly to ``finals``."""
    cfg = compute_study.arm_config(task, arm, len(finals), "cpu", [])
    d = compute_study.run_dir(out, task, arm)
    d.mkdir(parents=True)
    (d / "config.yaml").write_text(config.dump(cfg))
    per_env = runs.task_steps_per_env_step(cfg)
    total = cfg.num_iterations * cfg.batch_size
    rows = []
    for i in range(1, evals + 1):
        env = total * i // evals
        rows.append({"kind": "eval", "mode": "mean", "iteration": i, "env_steps": env,
                     "task_steps": env * per_env, "time": float(i),
                     "per_seed_mean": (finals * i / evals).tolist()})
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_compute_study_compares_at_equal_env_and_task_steps(tmp_path):
    """tree-m far above PPO at equal env steps (separated, P(improvement) 1) but equal to ppo-wide at
    its own task steps (not separated); tree-m1 is compared with ppo-wide at tree-m1's task steps,
    an earlier evaluation of ppo-wide."""
    task, seeds = "cartpole-swingup", 10
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 5, seeds)
    _fake_arm(tmp_path, task, "ppo", 100 + noise)
    _fake_arm(tmp_path, task, "ppo-wide", 400 + noise[::-1])
    _fake_arm(tmp_path, task, "tree-m", 400 + noise)
    _fake_arm(tmp_path, task, "tree-m1", 300 + noise)
    doc = compute_study.report(tmp_path, episodes=1, reps=500)
    rows = {r["arm"]: r for r in doc["tasks"][task]}
    assert set(rows) == {"ppo", "ppo-wide", "tree-m", "tree-m1"}  # no ppo+tree without a summary
    tree = rows["tree-m"]
    assert tree["vs_ppo_env"]["separated"] and tree["vs_ppo_env"]["p_improvement"][0] == 1.0
    assert not tree["vs_ppo_task"]["separated"]
    np.testing.assert_allclose(tree["vs_ppo_task"]["ppo_iqm"][0], stats.trim_mean(400 + noise, 0.25))
    # tree-m1 spends a quarter of tree-m's task steps (m = 4): ppo-wide's first evaluation of four
    m1 = rows["tree-m1"]
    wide_first = (400 + noise[::-1]) / 4
    np.testing.assert_allclose(m1["vs_ppo_task"]["ppo_iqm"][0], stats.trim_mean(wide_first, 0.25))
    assert m1["vs_ppo_task"]["p_improvement"][0] == 1.0
    assert m1["vs_ppo_task"]["ppo_arm"] == tree["vs_ppo_task"]["ppo_arm"] == "ppo-wide"
    text = compute_study.format_report(doc)
    assert "not separated" in text and "| tree-m | 10 |" in text
    assert "vs_ppo_env" not in rows["ppo"] and "vs_ppo_time" not in tree
    # at equal seconds (every synthetic arm trained 4 s): ppo-wide's final evaluation
    timed = {r["arm"]: r for r in compute_study.report(tmp_path, 1, 500, wall_clock=True)["tasks"][task]}
    assert timed["tree-m"]["vs_ppo_time"]["ppo_iqm"][0] == tree["vs_ppo_task"]["ppo_iqm"][0]
    assert "equal seconds" in compute_study.format_report(
        {"mode": "mean", "tasks": {task: list(timed.values())}})
    # with a complete ppo-wide1 (tree-m1's task steps as envs), tree-m1 is compared with its end
    _fake_arm(tmp_path, task, "ppo-wide1", 300 + noise[::-1])
    (compute_study.run_dir(tmp_path, task, "ppo-wide1") / "summary.json").write_text("{}")
    rows = {r["arm"]: r for r in compute_study.report(tmp_path, 1, 500)["tasks"][task]}
    m1 = rows["tree-m1"]["vs_ppo_task"]
    assert m1["ppo_arm"] == "ppo-wide1" and not m1["separated"]
    np.testing.assert_allclose(m1["ppo_iqm"][0], stats.trim_mean(300 + noise[::-1], 0.25))
    assert rows["tree-m"]["vs_ppo_task"]["ppo_arm"] == "ppo-wide" and "vs_ppo_env" not in rows["ppo-wide1"]
    # the docs' block renders the JSON that --report --json writes: each cell from the data
    results = tmp_path / "results"
    results.mkdir()
    (results / "study.json").write_text(json.dumps({
        "device": "cpu", "host": "a CPU", "jax": "0.0", "date": "2026-01-01T00:00:00+00:00",
        "command": "python benchmarks/compute_study.py --report", "arms": compute_study.ARMS,
        "modes": {"mean": doc}}))
    (results / "manifest.json").write_text(json.dumps(
        {"runs": {"study.json": {"render": [{"block": "compute-study"}]}}}))
    block = report.compute_study(results)
    line = next(x for x in block.splitlines() if x.startswith("| 1 | tree, m |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    iq, env, task_view = tree["iqm"], tree["vs_ppo_env"], tree["vs_ppo_task"]
    assert cells[5] == f"{iq[0]:.1f} [{iq[1]:.1f}, {iq[2]:.1f}]"
    assert cells[6].startswith(f"{env['ppo_iqm'][0]:.1f} [") and cells[6].endswith("; 1.00 [1.00, 1.00]")
    assert cells[7].startswith(f"{task_view['ppo_iqm'][0]:.1f} [") and cells[7].endswith("; not separated")
    assert "cartpole-swingup, deterministic evaluation (tree: K = 8, m = 4)" in block
    assert "`python benchmarks/compute_study.py --report`: CPU, a CPU, JAX 0.0" in block
    # arms trained on a GPU and reported on a CPU: the card is the training one
    data = json.loads((results / "study.json").read_text())
    (results / "study.json").write_text(json.dumps({**data, "trained_on": {task: ["NVIDIA H100"]}}))
    block = report.compute_study(results)
    assert "`python benchmarks/compute_study.py --report`: NVIDIA H100, JAX 0.0" in block


def test_compute_study_arms_cost_what_the_table_says():
    """ppo-wide has S times ppo's envs and env steps, S = tree-m's task steps per env step; the tree
    arms train ppo's env steps."""
    task = "cheetah-run"
    ppo, wide, wide1, tree, m1 = (compute_study.arm_config(task, a, 10, "cpu", [])
                                  for a in ("ppo", "ppo-wide", "ppo-wide1", "tree-m", "tree-m1"))
    s, s1 = runs.task_steps_per_env_step(tree), runs.task_steps_per_env_step(m1)
    a = compute_study.ARMS[task]
    assert s == a["branching"][0] * a["edge_steps"] and s1 == a["branching"][0]
    assert wide.env.num_envs == s * ppo.env.num_envs and wide1.env.num_envs == s1 * ppo.env.num_envs
    assert wide.train.total_env_steps == s * ppo.train.total_env_steps
    assert wide1.train.total_env_steps == s1 * ppo.train.total_env_steps
    assert tree.train.total_env_steps == ppo.train.total_env_steps == a["budget"]
    assert tree.tree.edge_steps == a["edge_steps"] and runs.task_steps_per_env_step(ppo) == 1


def _lookahead_file(path: pathlib.Path, task: str, mode: str, returns: list[float]) -> pathlib.Path:
    rows = [{"run": f"runs/{task}", "task": task, "factor": "run" if i == 0 else "width",
             "shape": f"shape{i}", "mode": mode, "episodes": 4, "task_steps_per_decision": 1 + 32 * i,
             "lookahead_s": 0.04 * i, "return_mean": r, "return_std": 1.0, "return_iqm": r, "wall_s": 1.0}
            for i, r in enumerate(returns)]
    path.write_text(json.dumps({"mode": mode, "episodes": 4, "rows": rows}))
    return path


def test_lookahead_report_joins_files_of_one_mode_and_refuses_mixed_modes(tmp_path, capsys):
    a = _lookahead_file(tmp_path / "a.json", "cartpole-swingup", "mean", [11.5, 22.5])
    b = _lookahead_file(tmp_path / "b.json", "walker-walk", "mean", [33.5])
    assert lookahead.main(["--report", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    for task, r in (("cartpole-swingup", "11.5"), ("cartpole-swingup", "22.5"), ("walker-walk", "33.5")):
        assert any(task in line and f"| {r} |" in line for line in out.splitlines()), (task, r)
    c = _lookahead_file(tmp_path / "c.json", "walker-walk", "argmax", [44.5])
    with pytest.raises(SystemExit):
        lookahead.main(["--report", str(a), str(c)])
    assert "modes argmax, mean" in capsys.readouterr().err


def test_lookahead_rows_pick_grid_rows_and_parts_join_in_grid_order(tmp_path, capsys):
    shapes = lookahead.grid("default")
    assert lookahead.main(["--list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert len(listed) == len(shapes) and shapes[5].label in listed[5]
    with pytest.raises(SystemExit):
        lookahead.main(["--list", "--rows", str(len(shapes))])
    assert f"no row {len(shapes)}" in capsys.readouterr().err

    def part(path, idx):
        rows = [{"run": "runs/w", "task": "walker-walk", "factor": shapes[i].factor,
                 "shape": shapes[i].label, "mode": "mean", "task_steps_per_decision": 1 + i,
                 "lookahead_s": 0.0, "return_mean": float(i), "return_std": 1.0,
                 "return_iqm": float(i), "wall_s": 1.0} for i in idx]
        path.write_text(json.dumps({"command": f"part {idx}", "mode": "mean", "episodes": 4,
                                    "rows": rows}))
        return str(path)

    a, b = part(tmp_path / "a.json", [3, 0]), part(tmp_path / "b.json", [1, 7])
    out = tmp_path / "all.json"
    assert lookahead.main(["--report", a, b, "--out", str(out)]) == 0
    joined = json.loads(out.read_text())
    assert [r["shape"] for r in joined["rows"]] == [shapes[i].label for i in (0, 1, 3, 7)]
    assert [q["command"] for q in joined["parts"]] == ["part [3, 0]", "part [1, 7]"]
    with pytest.raises(SystemExit, match="exists"):  # never overwritten unasked
        lookahead.main(["--report", a, b, "--out", str(out)])
    c = part(tmp_path / "c.json", [7])
    with pytest.raises(SystemExit):
        lookahead.main(["--report", a, b, c, "--out", str(tmp_path / "x.json")])
    assert "in two files" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
