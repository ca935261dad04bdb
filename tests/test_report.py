"""`benchmarks/report.py`: the docs' tables are what the committed data renders, a table shows the
numbers of its data (checked against values worked out by hand), and a changed number is caught."""

from __future__ import annotations

import json
import pathlib
import shutil
import sys

import pytest
import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import report  # noqa: E402

DOCS = list(report.DOCS)


def test_committed_docs_match_the_committed_data(capsys):
    assert report.main(["--check"]) == 0, capsys.readouterr().err


def _run(session: pathlib.Path, name: str, tree: dict, evals: list[tuple[int, float, list[float]]],
         train_rows: list[tuple[int, float, float]], summary: dict | None = None) -> None:
    d = session / name
    d.mkdir(parents=True)
    (d / "config.yaml").write_text(yaml.safe_dump({"task": "cartpole-swingup", "tree": tree,
                                                   "train": {"num_seeds": 2}}))
    lines = [{"kind": "train", "iteration": i + 1, "env_steps": s, "time": t, "sps": sps}
             for i, (s, t, sps) in enumerate(train_rows)]
    for steps, time, seeds in evals:
        for mode in ("mean", "sample"):  # sample rows: only in the runs table's last column
            lines.append({"kind": "eval", "env_steps": steps, "time": time, "mode": mode,
                          "per_seed_mean": seeds if mode == "mean" else [-1.0, -3.0]})
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))


def test_learning_tables_render_a_synthetic_folder(tmp_path):
    session = tmp_path / "cpu" / "s"
    # depth 0, cut (no summary): speed = harmonic mean of the rates after the first = 2 / (1/200 + 1/400)
    _run(session, "a", {"depth": 0}, evals=[(1000, 10.4, [100.0, 200.0]), (2000, 20.6, [300.0, 500.0])],
         train_rows=[(1024, 5.0, 100.0), (2048, 15.0, 200.0), (3072, 25.0, 400.0)])
    # depth 3, widths 4, 3, 2, levels pruned to 6 nodes: 1*4 + 4*3 + 6*2 = 28 edges, + the executed step
    _run(session, "b", {"depth": 3, "branching": [4, 3, 2], "max_width": 6, "variant": "C"},
         evals=[(1000, 11.0, [10.0, 30.0])], train_rows=[(1000, 9.0, 50.0)],
         summary={"env_steps_per_seed": 2000, "steps_per_s": 1234.5, "first_call_s": 3.3,
                  "wall_time_s": 12.6, "peak_device_bytes": 5 * 2**20,
                  "compile_s": {"iteration": 2.4, "evaluate": 1.6}})
    (session / "manifest.json").write_text(json.dumps({
        "card": "cpu", "host": "test host", "jax": "0.0",
        "runs": {"a": {"date": "2026-01-01", "command": "python a"},
                 "b": {"date": "2026-01-02T03:04:05+00:00", "command": "python b", "note": "Noted."}}}))
    text = report._by_depth(tmp_path, [report.Group("cartpole-swingup", {"depth 0": ["cpu/s/a"],
                                                                         "depth 3": ["cpu/s/b"]})])
    lines = text.splitlines()
    assert lines[:2] == [
        "1. `python a`: CPU, test host, JAX 0.0, 2026-01-01. Data: `cpu/s/`: a.",
        "2. `python b`: CPU, test host, JAX 0.0, 2026-01-02 03:04 UTC. Noted. Data: `cpu/s/`: b."]
    # the last column: the stochastic policy's last evaluation, (-1, -3) -> -2.0 ± 1.0
    assert "| a | 1 | 2 | - | 1 | 267 | - | - | - | 25 | 3k (cut) | 300, 500 | -2.0 ± 1.0 |" in lines
    assert "| b | 2 | 2 | C 4x3x2 | 29 | 1.23k | 3 | 2, 2 | 5 | 13 | 2k | 10, 30 | -2.0 ± 1.0 |" in lines
    # mean ± population std over the seeds' means: (100, 200) -> 150 ± 50, (300, 500) -> 400 ± 100
    assert "| cartpole-swingup | 1k | 150.0 ± 50.0 (10 s) | 20.0 ± 10.0 (11 s) |" in lines
    assert "|  | 2k | 400.0 ± 100.0 (21 s) |  |" in lines
    assert "-1.0" not in text and text.count("-2.0") == 2


def test_speed_table_renders_a_synthetic_run_and_skips_superseded_rows(tmp_path):
    head = {"device": "NVIDIA X", "jax": "9.9", "date": "2026-02-03T04:05:06+00:00", "command": "python e"}
    row = {"task": "t", "batch_size": 64, "n_substeps": 2, "task_sps": 1234567.5, "mjx_sps": 1000000.0,
           "ratio": 0.81, "task_compile_s": 1.24, "mjx_compile_s": 3.46}
    gpu = tmp_path / "gpu"
    gpu.mkdir()
    (gpu / "e.json").write_text(json.dumps({**head, "rows": [row]}))
    old = {**row, "task": "old", "superseded": "the model changed"}
    (gpu / "f.json").write_text(json.dumps({**head, "command": "python f", "rows": [old]}))
    # the folder's manifest places both files in the block, in their order; another block's file is left out
    (gpu / "manifest.json").write_text(json.dumps({"runs": {
        "f.json": {"render": [{"block": "env-gpu", "order": 2}]},
        "e.json": {"render": [{"block": "env-gpu", "order": 1}]},
        "g.json": {"render": [{"block": "tree-gpu"}]}}}))
    lines = report.env_gpu(tmp_path).splitlines()
    assert lines[0] == "1. `python e`: NVIDIA X, JAX 9.9, 2026-02-03 04:05 UTC."
    assert "| 1 | t | 64 | 2 | 1,234,568 | 1,000,000 | 0.810 | 1.2 | 3.5 |" in lines
    assert not any("old" in line for line in lines)
    assert lines[1] == "2. `python f`: NVIDIA X, JAX 9.9, 2026-02-03 04:05 UTC."


def test_ratio_table_renders_a_synthetic_report(tmp_path):
    """The ``ratio`` block (`benchmarks/ratio_study.py --report`'s JSON): per task an arm a row, its
    IQM and interval, P(arm > the defaults' arm) with "not separated" where it is, the defaults'
    arm marked; the command with its card, host and the manifest's note."""
    head = {"device": "cpu", "host": "2-core Test CPU", "jax": "9.9", "date": "2026-02-03T04:05:06+00:00",
            "command": "python r", "trained_on": ["cpu"]}
    arm = {"estimator": "exact", "update_leaf": "current", "seeds": 5, "env_steps": 163840, "complete": True}
    rows = [{**arm, "ratio_clip": "parts", "iqm": [30.0, 20.04, 40.06]},
            {**arm, "ratio_clip": "joint", "iqm": [80.0, 65.0, 95.0],
             "vs_defaults": {"p_improvement": [1.0, 1.0, 1.0], "separated": True}},
            {**arm, "ratio_clip": "joint", "update_leaf": "acting", "iqm": [25.0, 15.0, 35.0],
             "vs_defaults": {"p_improvement": [0.4, 0.125, 0.75], "separated": False}}]
    cpu = tmp_path / "cpu"
    cpu.mkdir()
    (cpu / "ratio.json").write_text(json.dumps({**head, "tasks": {"cartpole-swingup": rows}}))
    (cpu / "manifest.json").write_text(json.dumps({"runs": {
        "ratio.json": {"render": [{"block": "ratio", "note": "Trained here."}]}}}))
    lines = report.ratio_study(tmp_path).splitlines()
    assert lines[0] == "1. `python r`: CPU, 2-core Test CPU, JAX 9.9, 2026-02-03 04:05 UTC. Trained here."
    assert "| 1 | exact | parts | current | 5 | 164k | 30.0 [20.0, 40.1] | (defaults) |" in lines
    assert "| 1 | exact | joint | current | 5 | 164k | 80.0 [65.0, 95.0] | 1.00 [1.00, 1.00] |" in lines
    assert ("| 1 | exact | joint | acting | 5 | 164k | 25.0 [15.0, 35.0] | 0.40 [0.12, 0.75]; "
            "not separated |") in lines



def _study_json(folder: pathlib.Path, rows: list[dict], card: str, date: str, order: int) -> None:
    folder.mkdir(parents=True)
    (folder / "report.json").write_text(json.dumps({
        "device": "cpu", "host": "a CPU", "jax": "9.9", "date": f"{date}T01:02:03+00:00",
        "command": f"python s{order}", "trained_on": {"cheetah-run": [card]},
        "arms": {"cheetah-run": {"branching": [16], "edge_steps": 2}},
        "modes": {"mean": {"tasks": {"cheetah-run": rows}}}}))
    (folder / "manifest.json").write_text(json.dumps(
        {"runs": {"report.json": {"render": [{"block": "compute-study", "order": order}]}}}))


def test_headline_takes_tree_at_evaluation_from_a_study_of_the_same_card_with_its_own_ppo(tmp_path):
    """A study without ``ppo+tree`` gets the arm from another study of its task on the same card,
    named as compared with that study's own PPO run; one of another card is not used."""
    arm = {"seeds": 10, "env_steps": 122880, "task_steps": 122880}
    vs = {"ppo_iqm": [1.0, 0.5, 1.5], "p_improvement": [0.9, 0.8, 1.0], "separated": True}
    full = [{**arm, "arm": "ppo", "iqm": [150.0, 130.0, 180.0]},
            {**arm, "arm": "tree-m", "task_steps": 3932160, "iqm": [297.0, 258.0, 339.0],
             "vs_ppo_env": vs, "vs_ppo_task": {**vs, "separated": False}},
            {**arm, "arm": "ppo-wide", "task_steps": 3932160, "iqm": [481.0, 439.0, 519.0]}]
    plan = [{**arm, "arm": "ppo", "iqm": [153.6, 135.0, 184.8]},
            {**arm, "arm": "ppo+tree", "iqm": [196.6, 170.2, 232.1],
             "vs_ppo_env": {**vs, "separated": False}}]
    _study_json(tmp_path / "a", full, "NVIDIA H100", "2026-12-21", 1)
    _study_json(tmp_path / "b", plan, "NVIDIA H200", "2026-12-22", 2)
    row = report.headline(tmp_path).splitlines()[2]
    assert row.startswith("| cheetah-run | NVIDIA H100 | 2026-12-21 | 10 | 123k |") and row.endswith("| - |")
    shutil.rmtree(tmp_path / "b")
    _study_json(tmp_path / "b", plan, "NVIDIA H100", "2026-12-22", 2)
    lines = report.headline(tmp_path).splitlines()
    assert len(lines) == 3  # the study without tree arms has no row of its own
    assert lines[2].endswith("| 196.6 [170.2, 232.1]; env: = against its own PPO run, 153.6 [135.0, 184.8] "
                             "(2026-12-22) |")
    assert "| 297.0 [258.0, 339.0] (3.93M); env: above, task: = |" in lines[2]

def _copy(tmp_path: pathlib.Path) -> tuple[pathlib.Path, list[pathlib.Path]]:
    results = tmp_path / "results"
    shutil.copytree(report.RESULTS, results)
    docs = [tmp_path / d.name for d in DOCS]
    for src, dst in zip(DOCS, docs, strict=True):
        shutil.copy(src, dst)
    return results, docs


def test_a_changed_number_in_the_data_fails_the_check(tmp_path, capsys):
    results, docs = _copy(tmp_path)
    args = ["--check", "--results", str(results), "--docs", *map(str, docs)]
    assert report.main(args) == 0
    path = results / "cpu/learning-cpu-2026-12-15-cheetah/cheetah-run-depth3/metrics.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    last = max(i for i, r in enumerate(rows) if r["kind"] == "eval" and r["mode"] == "mean")
    rows[last]["per_seed_mean"][0] += 5.0
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    capsys.readouterr()
    assert report.main(args) == 1
    err = capsys.readouterr().err
    assert "learning.md: learning-cpu-depth differs" in err
    assert "headline" not in err and "env-gpu" not in err
    # the equal-compute study's report feeds its block and the README's headline
    study = results / "gpu/compute-h100-2026-12-21/report.json"
    data = json.loads(study.read_text())
    data["modes"]["mean"]["tasks"]["pendulum-swingup"][0]["iqm"][0] += 1.0
    study.write_text(json.dumps(data))
    assert report.main(args) == 1
    err = capsys.readouterr().err
    assert "learning.md: compute-study differs" in err and "README.md: headline differs" in err


def test_a_changed_table_fails_the_check_and_is_rewritten(tmp_path, capsys):
    results, docs = _copy(tmp_path)
    args = ["--results", str(results), "--docs", *map(str, docs)]
    text = docs[0].read_text()
    assert "| 2 | pendulum-swingup | 65536 | 1 | 145,913,690 |" in text
    docs[0].write_text(text.replace("| 2 | pendulum-swingup | 65536 | 1 | 145,913,690 |",
                                    "| 2 | pendulum-swingup | 65536 | 1 | 145,913,691 |"))
    assert report.main(["--check", *args]) == 1
    assert "benchmarks.md: env-gpu differs" in capsys.readouterr().err
    assert report.main(args) == 0  # rewrites the block from the data
    assert docs[0].read_text() == text
    assert report.main(["--check", *args]) == 0


@pytest.mark.parametrize("edit,message", [
    (lambda t: t.replace("<!-- report:env-gpu -->", "<!-- report:no-such-table -->"), "unknown block"),
    (lambda t: t.replace("<!-- /report -->", "", 1), "without its <!-- /report -->"),
])
def test_bad_markers_are_refused_and_the_doc_kept(tmp_path, capsys, edit, message):
    results, docs = _copy(tmp_path)
    docs[0].write_text(edit(docs[0].read_text()))
    before = docs[0].read_text()
    assert report.main(["--results", str(results), "--docs", *map(str, docs)]) == 2
    assert message in capsys.readouterr().err
    assert docs[0].read_text() == before


def test_missing_data_names_the_block_and_the_file(tmp_path, capsys):
    results, docs = _copy(tmp_path)
    (results / "gpu/tree_throughput-h100-2026-12-15b.json").unlink()
    assert report.main(["--check", "--results", str(results), "--docs", *map(str, docs)]) == 2
    err = capsys.readouterr().err
    assert "block tree-gpu:" in err and "tree_throughput-h100-2026-12-15b.json not found" in err


def test_malformed_data_is_one_line_naming_the_block(tmp_path, capsys):
    results, docs = _copy(tmp_path)
    path = results / "gpu/tree_throughput-h100-2026-12-15.json"
    data = json.loads(path.read_text())
    del data["rows"][1]["ratio"]
    path.write_text(json.dumps(data))
    before = docs[0].read_text()
    assert report.main(["--results", str(results), "--docs", *map(str, docs)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "report: block tree-gpu: the data has no field 'ratio'"
    assert docs[0].read_text() == before


def test_the_variance_doc_matches_the_committed_study():
    """docs/variance.md's tables are what the committed variance study folders render."""
    import variance_report

    assert variance_report.main(["--check"]) == 0


def test_variance_leaf_tables(tmp_path):
    """A ``--design leaf`` study renders its own table: per job and depth the leaf group's
    figures, the look-ahead in seconds (depth x edge steps x cartpole's 0.01 s control step), and
    for a shared measurement the paired ratio to its lowest depth beside the bound's
    gamma^(2 (d - d0) m); a run at its own checkpoints gets no ratio."""
    import variance_report

    def stats(nv):
        return {"variance": 2 * nv, "variance_ci": [nv, 3 * nv], "normalized_variance": nv,
                "normalized_variance_ci": [nv / 2, 2 * nv], "cosine": 0.5, "cosine_ci": [0.4, 0.6]}

    def config(depth, nv, ratio=None):
        c = {"depth": depth, "tree": {"depth": depth, "edge_steps": 4},
             "groups": {"proposal": stats(1.0), "leaf": stats(nv)}}
        if ratio is not None:
            c["ratio_to_base"] = {"leaf": {**stats(ratio), "base_depth": 1, "gamma_2d": 0.99 ** 16}}
        return c

    head = {"kind": "stmax-variance", "task": "cartpole-swingup", "seeds": 5, "batches": 32,
            "num_envs": 64, "num_steps": 32, "warmup": 200, "bootstrap": 1000, "gamma": 0.99,
            "device": "cpu", "date": "2026-12-22"}
    stage = tmp_path / "cartpole-swingup" / "init"
    stage.mkdir(parents=True)
    (stage / "C-m4-shared.json").write_text(json.dumps(
        {**head, "source": {"initial": True}, "normaliser": {"statistics": "visited states",
                                                             "steps": 232, "envs": 64},
         "configs": [config(1, 0.5), config(3, 0.25, ratio=0.5)]}))
    r30 = tmp_path / "cartpole-swingup" / "r30"
    r30.mkdir()
    (r30 / "C-m4-d2.json").write_text(json.dumps(
        {**head, "source": {"iterations": [40], "returns": [300.0], "final_returns": [900.0]},
         "configs": [config(2, 0.75)]}))
    doc = tmp_path / "variance.md"
    doc.write_text("<!-- variance:tables -->\n<!-- /variance -->\n")
    assert variance_report.main([str(tmp_path), "--doc", str(doc), "--figures", str(tmp_path / "f")]) == 0
    text = doc.read_text()
    rows = [line for line in text.splitlines() if line.startswith("| C-m4")]
    assert rows == [
        "| C-m4 | shared | 1 | 4 | 0.04 | 1 [0.5, 1.5] |  | 0.5 [0.25, 1] |  |  | 0.5 [0.4, 0.6] |",
        f"| C-m4 | shared | 3 | 4 | 0.12 | 0.5 [0.25, 0.75] | 1 [0.5, 1.5] | 0.25 [0.125, 0.5] | "
        f"0.5 [0.25, 1] | {0.99 ** 16:.3f} (to d1) | 0.5 [0.4, 0.6] |",
        "| C-m4 | own run | 2 | 4 | 0.08 | 1.5 [0.75, 2.25] |  | 0.75 [0.375, 1.5] |  |  | 0.5 [0.4, 0.6] |",
    ]
    assert "normaliser: statistics of the visited states (232 steps x 64 envs per seed)" in text
    assert "- C-m4-d2: checkpoint iterations per seed [40], returns [300.0] of final [900.0]" in text
    assert (tmp_path / "f" / "variance-leaf-cartpole-swingup.png").is_file()
    assert "variance-cartpole-swingup.png" not in text  # no value-leaf study: no proposal figure
