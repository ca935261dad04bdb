"""The distillation plan (`benchmarks/gpu_plan.py distill`), its table in `benchmarks/learning.py`
and its block in `benchmarks/report.py`.

1. The plan's runs, resolved through learning.py's own command line, against the specification
   written out here: per task, the CPU preset, 5 seeds, the CPU benchmark's env steps and
   evaluation period; depth 0 once, depth 1 (K = 8) and the best depth (widths 8, 2, 2) without and
   with each distillation coefficient; run folders unique.
2. `variance_study.py --design leaf`: its training runs and measurements against their
   specification.
3. The report block on a synthetic results folder: each cell is the value the data puts there
   (the last evaluation, the one nearest half the budget, depth 0's own mean as its tree-free
   return), a missing job is "not run", and no folder renders the placeholder.
4. learning.py's table shows the final stochastic and tree-free returns beside the deterministic.
"""

from __future__ import annotations

import json
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import gpu_plan  # noqa: E402
import learning  # noqa: E402
import report  # noqa: E402

# task -> (env steps per seed, eval.every, best depth): those of the committed CPU runs
SPEC = {"cartpole-swingup": (163_840, 10, 3), "pendulum-swingup": (614_400, 30, 2),
        "cheetah-run": (120_000, 20, 2)}


def test_plan_runs_are_the_specified_ones():
    runs = []
    for job, largs in gpu_plan.PLANS["distill"]:
        for cfg in learning.configs(learning.parser().parse_args(largs)):
            runs.append((job, cfg))
    seen = {}
    for job, cfg in runs:
        steps, every, _ = SPEC[cfg.task]
        assert cfg.train.total_env_steps == steps and cfg.eval.every == every, job
        assert cfg.train.num_seeds == 5 and cfg.env.num_envs == 64 and cfg.ppo.num_steps == 32, job
        assert cfg.tree.estimator == "snis" and cfg.tree.variant == "C", job
        key = (cfg.task, cfg.tree.depth, cfg.tree.shape_branching(), cfg.tree.distill_coef)
        assert key not in seen, (job, key)
        seen[key] = (job, learning.run_name(cfg))
    want = set()
    for task, (_, _, best) in SPEC.items():
        want.add((task, 0, (), 0.0))
        for c in (0.0, *gpu_plan.DISTILL_COEFS):
            want |= {(task, 1, (8,), c), (task, best, (8, 2, 2)[:best], c)}
    assert set(seen) == want
    assert len(gpu_plan.DISTILL_COEFS) >= 1 and all(c > 0 for c in gpu_plan.DISTILL_COEFS)
    folders = [f"{job}/{name}" for job, name in seen.values()]
    assert len(set(folders)) == len(folders)
    # the names the report block looks for are the plan's
    for task, (_, _, best) in SPEC.items():
        assert {f"{job}/{run}" for _, job, run in report._plan_runs(task, best)} == {
            f for f in folders if f.split("/")[1].startswith(task)}


def test_quick_check_overrides_steps_and_seeds():
    largs = ["cartpole-swingup", "--seeds", "5", "--steps", "150000", "--depths", "1"]
    assert gpu_plan.override(largs, 2048, 1) == ["cartpole-swingup", "--seeds", "1", "--steps", "2048",
                                                 "--depths", "1"]
    assert gpu_plan.override(["t"], None, 3) == ["t", "--seeds", "3"]
    assert gpu_plan.override(largs, None, None) == largs


def test_plan_record_keeps_earlier_calls(tmp_path):
    gpu_plan.write_record(tmp_path, "distill", {"a": "complete"}, {"a": ["x", "--steps", "1"]}, 2.0)
    gpu_plan.write_record(tmp_path, "distill", {"b": "exit 2", "a": "cut"}, {"b": ["y"]}, 3.0)
    held = json.loads((tmp_path / "plan.json").read_text())
    assert held == {"plan": "distill", "status": {"a": "cut", "b": "exit 2"},
                    "jobs": {"a": ["x", "--steps", "1"], "b": ["y"]}, "seconds": 5.0}
    gpu_plan.write_record(tmp_path, "smoke", {"c": "complete"}, {"c": []}, 1.0)  # another plan: anew
    assert json.loads((tmp_path / "plan.json").read_text())["jobs"] == {"c": []}


def test_stop_kills_jobs_that_ignore_the_interrupt_after_the_grace(tmp_path):
    """At the deadline every job gets SIGINT at once; one that does not end (a compile cannot take
    the signal) is killed, child processes included, once the shared grace has passed."""
    import subprocess
    import time

    stubborn = ("import signal, subprocess, sys, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); time.sleep(60)")
    polite = "import time; time.sleep(60)"
    procs = {n: (subprocess.Popen([sys.executable, "-c", code], start_new_session=True), None)
             for n, code in (("stubborn", stubborn), ("a", polite), ("b", polite))}
    time.sleep(1.0)  # the stubborn job has set its handler and started its child
    t0 = time.monotonic()
    gpu_plan.stop(procs, grace=2.0)
    took = time.monotonic() - t0
    assert 2.0 <= took < 5.0, took  # one grace for all, not one per job
    assert procs["a"][0].returncode != 0 and procs["stubborn"][0].returncode == -9
    pgid = procs["stubborn"][0].pid
    for _ in range(20):  # the killed child is reaped by init (a zombie until then)
        ps = subprocess.run(["ps", "-o", "stat=", "-g", str(pgid)], capture_output=True, text=True)
        alive = [st for st in ps.stdout.split() if not st.startswith("Z")]
        if not alive:
            break
        time.sleep(0.1)
    assert alive == [], f"the killed job's child still runs: {alive}"


def test_pack_leaves_the_checkpoints_unless_asked(tmp_path):
    import tarfile

    runs = tmp_path / "plan"
    (runs / "study" / "t-ppo" / "checkpoints").mkdir(parents=True)
    (runs / "study" / "t-ppo" / "checkpoints" / "ckpt_00000002.msgpack").write_bytes(b"x" * 100)
    (runs / "study" / "t-ppo" / "metrics.jsonl").write_text("{}\n")
    (runs / "plan.json").write_text("{}")
    for checkpoints, expected in ((False, set()), (True, {"plan/study/t-ppo/checkpoints",
                                                          "plan/study/t-ppo/checkpoints/ckpt_00000002.msgpack"})):
        gpu_plan.pack(runs, tmp_path / "p.tar.gz", checkpoints)
        with tarfile.open(tmp_path / "p.tar.gz") as tar:
            names = set(tar.getnames())
        assert {"plan/plan.json", "plan/study/t-ppo/metrics.jsonl"} <= names
        assert {n for n in names if "checkpoints" in n} == expected


def _curve(steps, means, stds):
    return {"env_steps": steps, "time": [1.0] * len(steps), "mean": means, "std": stds,
            "per_seed": [[m] for m in means]}


def _result(run, depth, mean, sample=None, proposal=None, distill_loss=None, complete=True):
    steps = [10_000, 20_000, 30_000, 40_000]
    return {"run": run, "task": "cartpole-swingup", "depth": depth, "seeds": 5,
            "task_steps_per_decision": {0: 1, 1: 8, 3: 56}[depth], "distill_loss": distill_loss,
            "summary": {"env_steps_per_seed": 40_960, "device": "Test GPU", "complete": complete},
            "curve": _curve(steps, *mean), "curve_sample": _curve(steps, *sample) if sample else None,
            "curve_proposal": _curve(steps, *proposal) if proposal else _curve([], [], [])}


def test_report_block_renders_the_plans_learning_json(tmp_path):
    assert report.distill(tmp_path).startswith("No results yet: `python benchmarks/gpu_plan.py distill")
    base = tmp_path / report.DISTILL[0]
    c = gpu_plan.DISTILL_COEFS[0]
    (base / "cartpole-base").mkdir(parents=True)
    (base / "cartpole-base" / "learning.json").write_text(json.dumps([
        _result("cartpole-swingup-depth0", 0, ([1, 2, 3, 4.0], [0.5, 0.5, 0.5, 0.25])),
        _result("cartpole-swingup-depth1", 1, ([10, 20, 30, 40.0], [1, 1, 1, 1.0]),
                sample=([5, 6, 7, 8.0], [2, 2, 2, 2.0]), proposal=([100, 200, 300, 400.0], [3, 3, 3, 3.0]),
                distill_loss=1.23456, complete=False)]))
    (base / f"cartpole-distill{c:g}").mkdir()
    (base / f"cartpole-distill{c:g}" / "learning.json").write_text(json.dumps([
        _result(f"cartpole-swingup-depth3-distill{c:g}", 3, ([11, 12, 13, 14.0], [0, 0, 0, 0.0]),
                sample=([1, 1, 1, 1.0], [0, 0, 0, 0.0]), proposal=([7, 8, 9, 9.5], [0, 0.1, 0, 0.5]),
                distill_loss=0.5)]))
    (base / "manifest.json").write_text(json.dumps({"card": "Test GPU", "jax": "9.9", "date": "2026-12-31"}))
    # the arguments a job ran with (plan.json) name its command, else the plan's own
    gpu_plan.write_record(base, "distill", {}, {"cartpole-base": ["cartpole-swingup", "--steps", "7"]}, 1.0)
    lines = report.distill(tmp_path).splitlines()
    plan = dict(gpu_plan.PLANS["distill"])
    assert lines[0] == ("1. `python benchmarks/learning.py cartpole-swingup --steps 7 --out "
                        "RUNS/cartpole-base`: Test GPU, JAX 9.9, 2026-12-31. Data: "
                        "`gpu/distill/cartpole-base/`: cartpole-swingup-depth0, cartpole-swingup-depth1.")
    job = f"cartpole-distill{c:g}"
    assert lines[1].startswith(f"2. `python benchmarks/learning.py {' '.join(plan[job])} --out RUNS/{job}`: "
                               "Test GPU")
    # depth 0: no tree; its tree-free return is its own mean; at half of 40k: the 20k evaluation
    assert "| depth 0 (PPO) | 1 | - | - | 4.0 ± 0.2 | 2.0 ± 0.5 (20k) | - | 1 | 41k |" in lines
    assert ("| depth 1, K=8 | 1 | 40.0 ± 1.0 | 8.0 ± 2.0 | 400.0 ± 3.0 | 200.0 ± 3.0 (20k) | 1.235 | 8 | "
            "41k (cut) |") in lines
    assert (f"| depth 3, 8x2x2, distill {c:g} | 2 | 14.0 ± 0.0 | 1.0 ± 0.0 | 9.5 ± 0.5 | 8.0 ± 0.1 (20k) | "
            "0.500 | 56 | 41k |") in lines
    assert f"| depth 1, K=8, distill {c:g} | - | - | - | - | - | - | - | not run |" in lines
    assert "| depth 3, 8x2x2 | - | - | - | - | - | - | - | not run |" in lines
    per_task = 1 + 2 * (1 + len(gpu_plan.DISTILL_COEFS))
    assert sum(line.startswith("| depth") for line in lines) == 3 * per_task


def test_learning_table_shows_the_sample_and_tree_free_returns(capsys):
    rows = [_result("cartpole-swingup-depth0", 0, ([1, 2, 3, 4.0], [0, 0, 0, 0.5])),
            _result("cartpole-swingup-depth1", 1, ([10, 20, 30, 40.0], [1, 1, 1, 1.0]),
                    sample=([5, 6, 7, 8.0], [2, 2, 2, 2.0]),
                    proposal=([100, 200, 300, 400.0], [3, 3, 3, 3.0]))]
    for r in rows:
        r.update(variant="C" if r["depth"] else "", budgets={}, distill_coef=0.5 if r["depth"] else 0.0,
                 summary={**r["summary"], "wall_time_s": 1.0, "steps_per_s": 10.0})
    rows[0]["curve_sample"] = _curve([40_000], [3.5], [0.5])
    learning.print_table(rows, [])
    out = capsys.readouterr().out.splitlines()
    head = [c.strip() for c in out[0].split("|")]
    cells = [[c.strip() for c in line.split("|")] for line in out[2:]]
    col = {name: head.index(name) for name in ("distill", "final return", "final sample",
                                               "final proposal (tree-free)")}
    assert [cells[0][col[k]] for k in col] == ["0", "4.0 ± 0.5", "3.5 ± 0.5", "4.0 ± 0.5"]
    assert [cells[1][col[k]] for k in col] == ["0.5", "40.0 ± 1.0", "8.0 ± 2.0", "400.0 ± 3.0"]


def test_commands_of_undistilled_tree_runs_pin_distillation_off():
    """A results block's command reproduces its runs with the current defaults: the manifests record
    tree runs trained at distill_coef 0 (the default then) with ``tree.distill_coef=0``."""
    # the committed undistilled tree runs' commands, as rendered, pin it; the distilled ones do not
    docs = (ROOT / "docs" / "learning.md").read_text()
    assert ("--depths 0,1,3 --branching 8,2,2 --set tree.distill_coef=0 eval.every=10 --out "
            "RUNS/cartpole-base`") in docs
    assert "--set eval.every=10 tree.distill_coef=0.1 --out RUNS/cartpole-distill0.1`" in docs
    # and every plan's jobs reproduce the committed undistilled runs
    for plan in ("estimators", "estimators-gpu", "depth-gpu"):
        for job, largs in gpu_plan.PLANS[plan]:
            for cfg in learning.configs(learning.parser().parse_args(largs)):
                assert cfg.tree.distill_coef == 0.0, (plan, job)


def test_ratio_plan_runs_every_arm_of_the_ratio_study_once():
    """`gpu_plan.py ratio`: per task (cartpole-swingup, pendulum-swingup) the six arms written out
    here (exact x {parts, joint} x {current, acting}, snis x {current, acting}), each at depth 2
    with widths [8, 2], the CPU preset, 5 seeds and 1M env steps; run folders unique."""
    want = {(task, est, clip, leaf) for task in ("cartpole-swingup", "pendulum-swingup")
            for est, clip, leaf in [("exact", "parts", "current"), ("exact", "parts", "acting"),
                                    ("exact", "joint", "current"), ("exact", "joint", "acting"),
                                    ("snis", "parts", "current"), ("snis", "parts", "acting")]}
    seen, folders = set(), []
    for job, largs in gpu_plan.PLANS["ratio"]:
        (cfg,) = learning.configs(learning.parser().parse_args(largs))
        assert cfg.tree.depth == 2 and cfg.tree.shape_branching() == (8, 2), job
        assert cfg.train.num_seeds == 5 and cfg.train.total_env_steps == 1_000_000, job
        assert cfg.env.num_envs == 64 and cfg.ppo.num_steps == 32, job
        key = (cfg.task, cfg.tree.estimator, cfg.ppo.ratio_clip, cfg.tree.update_leaf)
        assert key not in seen, job
        seen.add(key)
        folders.append(f"{job}/{learning.run_name(cfg)}")
    assert seen == want
    assert len(set(folders)) == len(folders)


BETA_JOB = re.compile(r"-shared-beta[0-9.]+$")


def test_leaf_design_trains_and_measures_a_learned_leaf_by_variant_behaviour_and_depth():
    """`variance_study.py --design leaf`, against its specification written out here. Training: a
    learned leaf, every evaluated checkpoint kept (for `stmax variance --at-return`), 5 seeds,
    327,680 env steps; on cartpole-swingup C with the proposal at depths 1 to 4 (with beta fixed at
    1, and learned), C/uniform, E/proposal, E/uniform at depths 2 to 4 (at depth 1 they train as
    C/proposal); held edges (C, proposal): cartpole-swingup m = 4 at depths 1 to 4, m = 16 at 1 and
    2, pendulum-swingup m = 16 at 1 to 3 (0.04 to 0.96 s of look-ahead); widths 8, 2, 2, 2 cut to
    the depth. Measurements: each run at its own depth at 30% and 70% of its return; per group
    the initial parameters and the lowest depth's checkpoints at every depth of the group, and
    (beta fixed) beta 0.001 and 10 at init and 70%; each after the run it reads."""
    import variance_study

    from stmax_mjx import config

    ns = type("A", (), {"out": "/tmp/leaf-plan", "tiny": False, "seeds": 5, "batches": 32,
                        "warmup": 200, "batches_per_call": 1, "train_set": None, "groups": None,
                        "tasks": list(variance_study.TASKS), "stages": None})()
    jobs = variance_study.plan_leaf(ns)
    cart = "cartpole-swingup"
    want = {(cart, "C", "proposal", 1, 1, False)} | {
        (cart, v, b, d, 1, False) for v in "CE" for b in ("proposal", "uniform") for d in (2, 3, 4)}
    want |= {(cart, "C", "proposal", d, 1, True) for d in (1, 2, 3, 4)}
    want |= {(cart, "C", "proposal", d, 4, False) for d in (1, 2, 3, 4)}
    want |= {(cart, "C", "proposal", d, 16, False) for d in (1, 2)}
    want |= {("pendulum-swingup", "C", "proposal", d, 16, False) for d in (1, 2, 3)}
    seen, runs = set(), {}
    for job in (j for j in jobs if j.kind == "train"):
        a = job.argv
        task, over = a[a.index("train") + 1], a[a.index("--set") + 1:a.index("--out")]
        cfg = config.load(task, overrides=[*over, f"train.num_seeds={a[a.index('--seeds') + 1]}"],
                          preset="cpu")
        assert cfg.tree.leaf == "learned" and cfg.train.num_seeds == 5, job.label
        assert cfg.tree.shape_branching() == (8, 2, 2, 2)[:cfg.tree.depth], job.label
        assert cfg.num_iterations * cfg.batch_size == 327_680, job.label
        assert cfg.eval.every == cfg.train.checkpoint_every == 10, job.label
        assert cfg.train.keep_checkpoints >= cfg.num_iterations // cfg.train.checkpoint_every
        assert cfg.tree.learn_beta or cfg.tree.beta_init == 1.0, job.label
        key = (cfg.task, cfg.tree.variant, cfg.tree.behaviour, cfg.tree.depth,
               cfg.tree.edge_steps, cfg.tree.learn_beta)
        assert key not in seen, job.label
        seen.add(key)
        runs[pathlib.Path(a[a.index("--out") + 1])] = key
    assert seen == want
    measures = [j for j in jobs if j.kind == "measure"]
    assert len({j.out for j in measures}) == len(measures)
    for j in measures:
        a = j.argv
        depths = tuple(int(x) for x in a[a.index("--depths") + 1:a.index("--batches")])
        stage = j.out.parent.name
        assert "tree.leaf=learned" in a and int(a[a.index("--batches") + 1]) == 32, j.label
        if stage == "init":
            assert j.needs is None and "--task" in a, j.label
        else:
            assert j.needs in runs and str(j.needs) == a[a.index("variance") + 1], j.label
            assert a[a.index("--at-return") + 1] == {"r30": "0.3", "r70": "0.7"}[stage], j.label
        if "-shared" not in j.out.stem:  # a run at its own depth
            assert depths == (runs[j.needs][3],) and stage != "init", j.label
        if BETA_JOB.search(j.out.stem):
            assert stage in ("init", "r70") and a[-a[::-1].index("--depths") - 2].startswith(
                "tree.beta_init="), j.label
    own = {(runs[j.needs], j.out.parent.name) for j in measures if "-shared" not in j.out.stem}
    assert own == {(k, st) for k in want for st in ("r30", "r70")}
    shared = [j for j in measures if j.out.stem.endswith("-shared")]
    assert len(shared) == 8 * 3  # every group at init, r30, r70
    assert len([j for j in measures if BETA_JOB.search(j.out.stem)]) == 7 * 2 * 2  # fixed-beta groups
    ns.stages = ["init"]  # the initial parameters alone: no training run
    init = variance_study.plan_leaf(ns)
    assert init and all(j.kind == "measure" and j.needs is None for j in init)


def test_jobs_share_a_compile_cache_that_the_pack_leaves_out(tmp_path, monkeypatch):
    """A plan's jobs get JAX's persistent compilation cache in RUNS/.jax_cache (so that a call
    resuming them on the same machine does not compile again); the pack holds the runs but neither
    the cache nor the checkpoints."""
    import tarfile

    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    env = gpu_plan.job_env(tmp_path, cache=True)
    assert env["JAX_COMPILATION_CACHE_DIR"] == str((tmp_path / ".jax_cache").resolve())
    assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    assert "JAX_COMPILATION_CACHE_DIR" not in gpu_plan.job_env(tmp_path, cache=False)
    for rel in (".jax_cache/xla_entry", "job/run/checkpoints/ckpt_1.msgpack", "job/run/metrics.jsonl"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("x")
    gpu_plan.pack(tmp_path, tmp_path.parent / "p.tar.gz")
    with tarfile.open(tmp_path.parent / "p.tar.gz") as tar:
        names = tar.getnames()
    assert f"{tmp_path.name}/job/run/metrics.jsonl" in names
    assert not any(".jax_cache" in n or "checkpoints" in n for n in names)
