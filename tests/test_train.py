"""Training runs end to end on CPU: the CLI, run directories, checkpoints and resuming."""

from __future__ import annotations

import json
import pathlib
import time

import jax
import numpy as np
import pytest

from stmax_mjx import checkpoint, cli, config, train
from stmax_mjx.tree import TreeShape

TINY = ["env.num_envs=8", "env.reset_pool=16", "ppo.num_steps=8", "ppo.num_epochs=2",
        "ppo.num_minibatches=2", "network.policy_hidden=[16]", "network.value_hidden=[16]",
        "eval.every=2", "eval.num_envs=2", "train.checkpoint_every=2", "train.total_env_steps=384",
        "train.num_seeds=2"]


def _cfg(extra=()):
    return config.load("cartpole-balance", overrides=[*TINY, *extra], preset="none")


def _train_rows(run_dir):
    return [r for r in train.read_metrics(run_dir) if r["kind"] == "train"]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "full"
    train.train(_cfg(), out, progress=False)
    return out


def test_run_directory_contents(full_run):
    for name in ("config.yaml", "metrics.jsonl", "summary.json"):
        assert (full_run / name).is_file(), name
    assert not list(full_run.glob("*.csv"))  # metrics.jsonl is the one file of the rows
    summary = json.loads((full_run / "summary.json").read_text())
    assert summary["complete"] and summary["iterations"] == 6 and summary["num_seeds"] == 2
    evals = [r for r in train.read_metrics(full_run) if r["kind"] == "eval"]
    assert {r["mode"] for r in evals} == {"mean", "sample"}
    assert all(len(r["per_seed_mean"]) == 2 and np.isfinite(r["return_mean"]) for r in evals)
    assert train.load_run_config(full_run) == _cfg()
    # compute: at depth 0 one task step per env step
    assert all(r["task_steps"] == r["env_steps"] for r in train.read_metrics(full_run))
    assert summary["task_steps_per_seed"] == summary["env_steps_per_seed"]
    assert [p.name for p in checkpoint.list_checkpoints(full_run / "checkpoints")] == [
        "ckpt_00000002.msgpack", "ckpt_00000004.msgpack", "ckpt_00000006.msgpack"]


TIMING = {"time", "sps"}  # wall-clock fields of the logged records; everything else is computed


def _final_state(run_dir):
    """(name, metadata but its time, (path, numpy array) of every leaf) of the newest checkpoint."""
    path = checkpoint.find(run_dir / "checkpoints")
    template = train.Trainer.for_config(train.load_run_config(run_dir)).template()
    state, meta = checkpoint.load(path, template)
    leaves = [(jax.tree_util.keystr(p), np.asarray(jax.random.key_data(x)
                                                    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
                                                    else x))
              for p, x in jax.tree_util.tree_flatten_with_path(state)[0]]
    return path.name, {k: v for k, v in meta.items() if k != "time"}, leaves


def assert_same_run(want_dir, got_dir):
    """Every logged train and eval record of two runs, bit for bit (but their timings), and every
    array of their final checkpoints (parameters, optimiser state, normaliser, env states, keys,
    episode returns, iteration count).

    Bitwise equality rests on both runs executing the same executables: a resume in the same
    process reuses the first run's (`Trainer.for_config`); a resuming process compiles the same
    HLO, with the same XLA flags on the same device, to the same executable (or loads it from the
    persistent cache). Other XLA flags or another device may change the last bits."""
    want, got = train.read_metrics(want_dir), train.read_metrics(got_dir)
    assert [(r["kind"], r["iteration"], r.get("mode")) for r in got] == [
        (r["kind"], r["iteration"], r.get("mode")) for r in want]
    for a, b in zip(want, got, strict=True):
        assert set(b) == set(a)
        for k in [k for k in a if k not in TIMING]:
            np.testing.assert_array_equal(b[k], a[k], err_msg=f"{a['kind']} {a.get('mode', '')} "
                                                               f"iteration {a['iteration']} {k}")
    (want_name, want_meta, want_leaves), (got_name, got_meta, got_leaves) = map(
        _final_state, (want_dir, got_dir))
    assert (got_name, got_meta) == (want_name, want_meta)
    assert [p for p, _ in got_leaves] == [p for p, _ in want_leaves]
    for (path, a), (_, b) in zip(want_leaves, got_leaves, strict=True):
        np.testing.assert_array_equal(b, a, err_msg=f"final checkpoint {path}")


def test_resume_reproduces_uninterrupted_run(full_run, tmp_path):
    """Stopped right after a checkpoint and resumed: the same run, bit for bit."""
    out = tmp_path / "resumed"
    train.train(_cfg(), out, progress=False, stop_after=3)   # killed after iteration 3 ...
    assert checkpoint.find(out / "checkpoints").name == "ckpt_00000003.msgpack"
    train.train(_cfg(), out, progress=False, resume=True)     # ... and continued
    assert [r["iteration"] for r in _train_rows(out)] == [1, 2, 3, 4, 5, 6]
    assert_same_run(full_run, out)


def test_stopped_while_evaluating_resumes_from_that_checkpoint(full_run, tmp_path, monkeypatch):
    """Killed while evaluating iteration 4 (its checkpoint is written before the evaluation) and
    resumed: it goes on from checkpoint 4, evaluates iteration 4 again (the partial run's records
    of it dropped), and is the uninterrupted run, bit for bit."""
    evaluate = train.Trainer.evaluate
    calls = []

    def killed_in_second_evaluation(self, ts, keys):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(self, ts, keys)

    out = tmp_path / "resumed"
    with monkeypatch.context() as m, pytest.raises(KeyboardInterrupt):
        m.setattr(train.Trainer, "evaluate", killed_in_second_evaluation)
        train.train(_cfg(), out, progress=False)
    assert checkpoint.find(out / "checkpoints").name == "ckpt_00000004.msgpack"
    assert [r["iteration"] for r in train.read_metrics(out) if r["kind"] == "eval"] == [2, 2]
    train.train(_cfg(), out, progress=False, resume=True)
    assert [r["iteration"] for r in _train_rows(out)] == [1, 2, 3, 4, 5, 6]
    assert_same_run(full_run, out)


# The compiled sizes of tests/test_eval_record.py's `tree_run` (its TINY + TREE; the keys that
# differ only steer the host loop): its training iteration is the same executable.
TREE = ["tree.depth=1", "tree.branching=[4]", "train.total_env_steps=256"]


@pytest.fixture
def tree_compiles():
    """Compile without writing the persistent cache (reads still hit it), for this test only: see
    `no_cache_writes` in tests/conftest.py (module-scoped there, so it would cover the rest of this
    module)."""
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)
    yield
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before)


def test_tree_policy_resume_reproduces_uninterrupted_run(tree_compiles, tmp_path, monkeypatch):
    """A depth-1 SoftTreeMax run, evaluated every 2 iterations, killed while it trains past its
    checkpoint (records of an iteration after it are in the log) and resumed: the same run, bit
    for bit."""
    cfg = config.load("pendulum-swingup", overrides=[*TINY, *TREE], preset="none")
    assert cfg.num_iterations == 4 and cfg.eval.every == cfg.train.checkpoint_every == 2
    train.train(cfg, tmp_path / "full", progress=False)

    run_iteration = train.Trainer.run_iteration

    def killed_in_iteration_4(self, ts):
        if int(ts.iteration[0]) == 3:
            raise KeyboardInterrupt
        return run_iteration(self, ts)

    out = tmp_path / "resumed"
    with monkeypatch.context() as m, pytest.raises(KeyboardInterrupt):
        m.setattr(train.Trainer, "run_iteration", killed_in_iteration_4)
        train.train(cfg, out, progress=False)
    assert [p.name for p in checkpoint.list_checkpoints(out / "checkpoints")] == ["ckpt_00000002.msgpack"]
    assert [r["iteration"] for r in _train_rows(out)] == [1, 2, 3]
    train.train(cfg, out, progress=False, resume=True)
    assert [r["iteration"] for r in _train_rows(out)] == [1, 2, 3, 4]
    assert [(r["iteration"], r["mode"]) for r in train.read_metrics(out) if r["kind"] == "eval"] == [
        (i, m) for i in (2, 4) for m in ("mean", "sample", "proposal")]
    # compute: each env step of a tree run costs its expansion's task steps (edges, chosen child reused)
    edges = TreeShape(cfg.tree.shape_branching(), max_width=cfg.tree.max_width).edges
    assert all(r["task_steps"] == edges * r["env_steps"] for r in train.read_metrics(out))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["task_steps_per_seed"] == edges * summary["env_steps_per_seed"]
    assert_same_run(tmp_path / "full", out)


def test_iterations_per_call_logs_the_same_run(full_run, tmp_path):
    """Two iterations per jitted call (a scan) train and log what one per call does."""
    out = tmp_path / "scanned"
    cfg = _cfg(["train.iterations_per_call=2"])  # compiled first here: its compiles are timed
    summary = train.train(cfg, out, progress=False)
    assert summary["complete"] and summary["iterations"] == 6
    assert set(summary["compile_s"]) == {"iteration", "evaluate"}
    assert all(s > 0 for s in summary["compile_s"].values())
    again = train.train(cfg, tmp_path / "again", progress=False)  # same process: nothing compiles
    assert again["compile_s"] == {}
    keys = ["loss", "pg_loss", "v_loss", "entropy", "approx_kl", "reward_mean", "grad_norm"]
    want, got = _train_rows(full_run), _train_rows(out)
    assert [r["iteration"] for r in got] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(want, got, strict=True):
        for k in keys:
            np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-7,
                                       err_msg=f"iteration {a['iteration']} {k}")
    ev = [(r["iteration"], r["mode"], r["return_mean"])
          for r in train.read_metrics(out) if r["kind"] == "eval"]
    ev_want = [(r["iteration"], r["mode"], r["return_mean"])
               for r in train.read_metrics(full_run) if r["kind"] == "eval"]
    assert [e[:2] for e in ev] == [e[:2] for e in ev_want]
    np.testing.assert_allclose([e[2] for e in ev], [e[2] for e in ev_want], rtol=1e-5)


def test_logged_speeds_hold_when_dispatch_blocks(tmp_path, monkeypatch):
    """On a GPU, dispatching a call can block until it is nearly done. Simulated here by a
    dispatch that blocks for 0.2 s: every call then takes about 0.2 s, and the logged speeds must
    say so (a host running one call behind would time the call before each evaluation by the
    evaluation's dispatch)."""
    run_iteration = train.Trainer.run_iteration

    def blocking(self, ts):
        out = jax.block_until_ready(run_iteration(self, ts))
        time.sleep(0.2)
        return out

    monkeypatch.setattr(train.Trainer, "run_iteration", blocking)
    cfg = _cfg(["eval.every=3", "train.checkpoint_every=3"])
    summary = train.train(cfg, tmp_path / "run", progress=False)
    call_s = [cfg.batch_size * cfg.train.num_seeds / r["sps"] for r in _train_rows(tmp_path / "run")]
    assert len(call_s) == 6
    np.testing.assert_allclose(call_s[1:], 0.2, rtol=0.5)  # the first call also compiles
    steady = sum(call_s[1:])
    np.testing.assert_allclose(summary["steps_per_s"], 5 * cfg.batch_size * cfg.train.num_seeds / steady,
                               rtol=1e-6)


def test_refuses_existing_run_dir_unless_forced(full_run, tmp_path, capsys):
    before = (full_run / "metrics.jsonl").read_text()
    rc = cli.main(["train", "cartpole-balance", "--out", str(full_run), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "--force" in err and "Traceback" not in err
    assert (full_run / "metrics.jsonl").read_text() == before


def test_a_run_directory_being_trained_is_refused_and_kept(full_run, tmp_path, capsys):
    """While another process trains into a run directory (here: holds its lock), `--force` and
    `--resume` of it stop with one line and change nothing; once that process ends, the directory
    is free again."""
    import shutil
    import subprocess
    import sys

    run = tmp_path / "busy"
    shutil.copytree(full_run, run)
    before = {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from stmax_mjx.runs import RunDirLock; "
         "RunDirLock(sys.argv[1]).acquire(); print('held', flush=True); sys.stdin.read()", str(run)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for argv in (["train", "cartpole-balance", "--out", str(run), "--force", "--no-progress"],
                     ["train", "--resume", str(run), "--no-progress"]):
            assert cli.main(argv) == 2
            err = capsys.readouterr().err
            assert "in use" in err and str(run) in err and "Traceback" not in err
        assert {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    with train.RunDirLock(run) as held:  # the holder's lock ended with its process
        assert held._fd is not None


def test_corrupt_and_missing_checkpoints(full_run, tmp_path):
    template = train.Trainer.for_config(_cfg()).template()
    state, meta = checkpoint.load(checkpoint.find(full_run / "checkpoints"), template,
                                  expect={"task": "cartpole-balance"})
    assert meta["iteration"] == 6
    bad = tmp_path / "ckpt_00000001.msgpack"
    bad.write_bytes(b"\x93garbage" * 10)
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.load(bad, template)
    truncated = tmp_path / "ckpt_00000002.msgpack"
    truncated.write_bytes(checkpoint.find(full_run / "checkpoints").read_bytes()[:1000])
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.load(truncated, template)
    with pytest.raises(checkpoint.CheckpointError, match="does not exist"):
        checkpoint.load(tmp_path / "nope.msgpack", template)
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.find(tmp_path / "empty")
    with pytest.raises(checkpoint.CheckpointError, match="task"):
        checkpoint.load(checkpoint.find(full_run / "checkpoints"), template,
                        expect={"task": "walker-walk"})


def test_interrupted_write_leaves_last_checkpoint_loadable(full_run, tmp_path, monkeypatch):
    import os

    template = train.Trainer.for_config(_cfg()).template()
    ck = tmp_path / "ck"
    state, _ = checkpoint.load(checkpoint.find(full_run / "checkpoints"), template)
    checkpoint.save(ck, 1, state, {"task": "cartpole-balance"})

    real_replace = os.replace

    def crash(src, dst, *args, **kwargs):
        if pathlib.Path(dst).parent == ck:  # only the checkpoint's rename; other threads' go on
            raise KeyboardInterrupt  # killed between writing the temp file and renaming it
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save(ck, 2, state, {"task": "cartpole-balance"})
    monkeypatch.undo()
    assert checkpoint.find(ck).name == "ckpt_00000001.msgpack"
    checkpoint.load(checkpoint.find(ck), template)


def test_resume_killed_while_dropping_records_keeps_the_earlier_ones(tmp_path, monkeypatch):
    """A resume drops the records after its checkpoint and the checkpoint's evaluation (which it
    redoes); killed while it does, it keeps every record it had (metrics.jsonl is replaced
    atomically), and the next resume drops them."""
    import os

    log = train.MetricsLog(tmp_path)
    records = [{"kind": "train", "iteration": i, "loss": i / 7} for i in (1, 2, 3)]
    records.insert(2, train.eval_record(np.arange(4.0).reshape(2, 2), "mean", 2, 128, 1.5))
    for r in records:
        log.write(r)
    with monkeypatch.context() as m, pytest.raises(KeyboardInterrupt):
        m.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt))
        log.truncate(2)  # killed before the new file takes the old one's place
    assert train.read_metrics(tmp_path) == records
    log.truncate(2)
    assert train.read_metrics(tmp_path) == records[:2]  # train 1 and 2
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == ["metrics.jsonl"]


def test_hooks_run_after_each_call_and_log_their_records(full_run, tmp_path):
    """`train(..., hooks=[...])`: each hook sees every call (its state, iteration, env steps and the
    call's records, eval rows included) and what it returns goes to metrics.jsonl, with the
    iteration, env steps and time filled in."""
    calls = []

    def hook(call):
        calls.append((call.iteration, call.env_steps, [r["kind"] for r in call.records]))
        assert jax.tree.leaves(call.state.params)[0].shape[0] == 2  # seeds
        return [{"kind": "probe", "n": len(calls)}] if call.iteration % 3 == 0 else None

    out = tmp_path / "run"
    train.train(_cfg(), out, progress=False, hooks=[hook])
    steps = _cfg().batch_size
    assert calls == [(i, i * steps, ["train"] + ["eval"] * 2 * (i % 2 == 0)) for i in range(1, 7)]
    probes = [r for r in train.read_metrics(out) if r["kind"] == "probe"]
    assert [(r["iteration"], r["env_steps"], r["n"]) for r in probes] == [(3, 3 * steps, 3),
                                                                         (6, 6 * steps, 6)]
    assert all(isinstance(r["time"], float) for r in probes)
    def evals(run):  # the same run as without the hook
        return [{k: v for k, v in r.items() if k != "time"} for r in train.read_metrics(run)
                if r["kind"] == "eval"]

    assert evals(out) == evals(full_run)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["train", "cartpole-flip", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "unknown task" in err and "Traceback" not in err
    assert cli.main(["train", "cartpole-balance", "--set", "ppo.num_minibatches=7",
                     "--out", str(tmp_path / "y")]) == 2
    assert "does not divide" in capsys.readouterr().err
    assert cli.main(["train", "--resume", str(tmp_path / "missing")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


SMOKE_THRESHOLD = 600.0  # deterministic evaluation return; an untrained policy scores ~250-450


def test_cli_train_cartpole_balance_learns(tmp_path, capsys):
    """`stmax train cartpole-balance` with the CPU preset, shortened: the evaluation return rises
    above SMOKE_THRESHOLD (with seed 0 the CPU preset reaches ~1000 after ~120k env steps)."""
    out = tmp_path / "smoke"
    rc = cli.main(["train", "cartpole-balance", "--preset", "cpu", "--out", str(out), "--no-progress",
                   "--set", "train.total_env_steps=160000", "eval.every=20", "eval.num_envs=8"])
    assert rc == 0, capsys.readouterr().err
    evals = [r for r in train.read_metrics(out) if r["kind"] == "eval" and r["mode"] == "mean"]
    first, last = evals[0]["return_mean"], evals[-1]["return_mean"]
    assert last > SMOKE_THRESHOLD, f"eval returns {[round(r['return_mean']) for r in evals]}"
    assert last > first


def test_resume_skips_a_corrupt_newest_checkpoint(full_run, tmp_path, capsys):
    """`stmax train --resume`: a corrupt newest checkpoint is named in one warning line, the newest
    valid one is used (said with its iteration and env steps), the metrics after it are dropped and
    recomputed: the uninterrupted run again. Only where none reads, the one-line error."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(full_run, out)
    (out / "summary.json").unlink()
    bad = out / "checkpoints" / "ckpt_00000006.msgpack"
    bad.write_bytes(bad.read_bytes()[:1000])  # e.g. a disk that filled up
    assert cli.main(["train", "--resume", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err.splitlines()
    good = out / "checkpoints" / "ckpt_00000004.msgpack"
    [warning] = [line for line in err if line.startswith("warning:")]
    assert warning.startswith(f"warning: checkpoint {bad} (") and warning.endswith(
        f") is unreadable; using {good}")
    steps = _cfg().batch_size
    assert f"resuming from iteration 4 ({4 * steps} env steps per seed, ckpt_00000004.msgpack)" in err
    assert [r["iteration"] for r in _train_rows(out)] == [1, 2, 3, 4, 5, 6]
    assert_same_run(full_run, out)
    for p in checkpoint.list_checkpoints(out / "checkpoints"):
        p.write_bytes(b"\x93garbage")
    assert cli.main(["train", "--resume", str(out), "--no-progress"]) == 2
    header, error = capsys.readouterr().err.strip().splitlines()  # the run's line, the error's
    assert header.startswith("stmax train") and error.startswith("stmax train: error: checkpoint ")
    assert "ckpt_00000006.msgpack is corrupt" in error


def test_compile_status_on_the_bar_and_without_one():
    """While compiling: the bar's postfix reads "compiling N s", ticking; without a bar a line when
    it starts and one with the seconds when it ends."""
    import io

    from stmax_mjx.progress import CompileStatus

    class Bar:
        def __init__(self):
            self.postfix = []

        def set_postfix_str(self, s, refresh=True):
            self.postfix.append(s)

    bar = Bar()
    status = CompileStatus("the training iteration", bar, interval=0.01).start()
    time.sleep(0.1)
    seconds = status.stop()
    assert 0.1 <= seconds < 5 and status.stop() == seconds
    assert len(bar.postfix) >= 3 and set(bar.postfix[:-1]) == {"compiling 0 s"}
    assert bar.postfix[-1] == ""  # cleared for the training postfix
    n = len(bar.postfix)
    time.sleep(0.05)
    assert len(bar.postfix) == n  # the ticker has stopped
    stream = io.StringIO()
    status = CompileStatus("the training iteration", stream=stream).start()
    assert stream.getvalue() == "compiling the training iteration...\n"
    status.stop()
    assert stream.getvalue().splitlines()[1] == "compiled the training iteration in 0 s"


def test_cli_train_says_rounding_and_padding_once(tmp_path, capsys, monkeypatch):
    """The rounded budget and the padded branching, each one line at the start of `stmax train`
    (training itself stubbed out: nothing compiles); the run directory's config states the shape."""
    seen = {}

    def fake_train(cfg, out, **kwargs):
        seen["cfg"] = cfg
        return {"env_steps_per_seed": cfg.num_iterations * cfg.batch_size, "wall_time_s": 0.0}

    monkeypatch.setattr(train, "train", fake_train)
    args = ["train", "cartpole-swingup", "--preset", "none", "--out", str(tmp_path / "r"),
            "--set", "tree.depth=3", "tree.branching=[8]", "env.num_envs=32", "ppo.num_steps=8",
            "train.total_env_steps=1000"]
    assert cli.main(args) == 0
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "tree.branching [8] padded to [8, 8, 8] for tree.depth=3"
    assert err[1] == ("train.total_env_steps 1000 -> 1024: whole iterations of env.num_envs 32 x "
                      "ppo.num_steps 8 = 256 env steps")
    assert sum("padded" in e for e in err) == 1 and sum("total_env_steps" in e for e in err) == 1
    assert seen["cfg"].tree.branching == (8, 8, 8)
    assert config.from_run_dict(config.yaml.safe_load(config.dump(seen["cfg"]))).tree.branching == (8, 8, 8)
    args[-1] = "train.total_env_steps=1024"  # whole iterations, a full branching list: nothing said
    args[args.index("tree.branching=[8]")] = "tree.branching=[8,8,8]"
    assert cli.main(args) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and err[0].startswith("stmax train") and err[1].startswith("done:")
