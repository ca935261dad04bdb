"""`stmax eval`, `stmax record` and `stmax plot` on CPU, from one tiny run trained in the module.

The rendering tests need a headless OpenGL backend (``MUJOCO_GL=egl`` with Mesa's EGL, see
docs/evaluation.md); they are skipped, with the reason, where none can be made to work.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported, where this module is first

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from stmax_mjx import cli, config, evaluate, plot, record, train  # noqa: E402

TINY = ["env.num_envs=8", "env.reset_pool=16", "ppo.num_steps=8", "ppo.num_epochs=2",
        "ppo.num_minibatches=2", "network.policy_hidden=[16]", "network.value_hidden=[16]",
        "eval.every=0", "eval.num_envs=2", "train.checkpoint_every=1", "train.total_env_steps=128",
        "train.num_seeds=2"]  # the compiled sizes of tests/test_train.py's run: one compile for both
STEPS, W, H = 40, 64, 48
REC_ARGS = ["--max-steps", str(STEPS), "--width", str(W), "--height", str(H), "--no-progress"]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("eval") / "run"
    train.train(config.load("cartpole-balance", overrides=TINY, preset="none"), out, progress=False)
    return out


@pytest.fixture(scope="module")
def gl() -> None:
    """Skip when no headless OpenGL backend works here."""
    import mujoco

    try:
        record.ensure_gl_backend()
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>")
        r = mujoco.Renderer(m, 16, 16)
        r.close()
    except Exception as e:
        pytest.skip(f"no headless OpenGL backend (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}")


def _files(root: pathlib.Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def _one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"stmax {command}: error: "), err
    return err


# -- record ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(run, gl, tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("rec") / "cartpole"
    assert cli.main(["record", str(run), "--out", str(out), *REC_ARGS]) == 0
    return out


def test_record_writes_video_trajectory_summary(recording):
    assert _files(recording) == {"episode_0.mp4", "trajectory.npz", "summary.json"}
    assert not [p for p in recording.parent.iterdir() if p.name.startswith(".")]  # no temp folder


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # imageio runs ffmpeg to decode
def test_recorded_video_decodes_and_is_not_blank(recording):
    import imageio.v3 as iio

    frames = iio.imread(recording / "episode_0.mp4")
    assert frames.shape == (STEPS + 1, H, W, 3)  # the initial state and one frame per step
    assert frames.std() > 10


def test_recorded_trajectory_is_consistent(recording):
    import tasks

    task = tasks.load("cartpole-balance")
    summary = json.loads((recording / "summary.json").read_text())
    with np.load(recording / "trajectory.npz") as z:
        traj = {k: z[k] for k in z.files}
    assert set(summary["trajectory_keys"]) == set(traj)
    assert traj["lengths"].tolist() == [STEPS] == summary["lengths"]
    assert traj["observations"].shape == (1, STEPS, task.obs_size)
    assert traj["actions"].shape == (1, STEPS, task.action_size)
    assert traj["rewards"].shape == (1, STEPS)
    assert traj["qpos"].shape == (1, STEPS + 1, task.mj_model.nq)
    assert traj["qvel"].shape == (1, STEPS + 1, task.mj_model.nv)
    assert not set(record.CANDIDATE_KEYS) & set(traj)  # a depth-0 policy has no candidates
    for k in ("observations", "actions", "rewards", "qpos", "qvel"):
        assert np.isfinite(traj[k]).all(), k
    assert (traj["actions"] >= task.action_low).all() and (traj["actions"] <= task.action_high).all()
    np.testing.assert_allclose(traj["rewards"].sum(), summary["returns"][0], rtol=1e-5)
    np.testing.assert_allclose(traj["returns"], summary["returns"], rtol=1e-6)
    # the first observation is dm-control's observation of the recorded initial state
    from dm_control.rl.control import flatten_observation

    env = task.dm_control_env(seed=0)
    env.reset()
    with env.physics.reset_context():
        env.physics.data.qpos[:] = traj["qpos"][0, 0]
        env.physics.data.qvel[:] = traj["qvel"][0, 0]
    dm_obs = flatten_observation(env.task.get_observation(env.physics))["observations"]
    np.testing.assert_allclose(traj["observations"][0, 0], dm_obs, atol=1e-5)
    assert summary["task"] == "cartpole-balance" and summary["iteration"] == 2
    assert summary["settings"]["width"] == W and summary["settings"]["fps"] == 60


def test_plot_recording(recording, tmp_path):
    out = tmp_path / "rewards.png"
    assert cli.main(["plot", "--recording", str(recording), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_failed_recording_leaves_nothing(run, gl, tmp_path, monkeypatch):
    calls = []

    def broken(self, *args, **kwargs):
        calls.append(1)
        if len(calls) > 3:
            raise RuntimeError("renderer broke")
        return np.zeros((H, W, 3), np.uint8)

    monkeypatch.setattr(record.Frames, "render", broken)
    policy = evaluate.load_policy(run)
    out = tmp_path / "deep" / "rec"
    with pytest.raises(RuntimeError, match="renderer broke"):
        record.record(policy, out, max_steps=STEPS, width=W, height=H, progress=False)
    assert _files(tmp_path) == set()


# -- eval ------------------------------------------------------------------------------------------


def test_eval_mjx_returns_each_episode(run, capsys):
    assert cli.main(["eval", str(run), "--episodes", "3", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["backend"] == "mjx" and r["mode"] == "mean" and r["episodes"] == 3
    assert len(r["returns"]) == 3 and np.isfinite(r["returns"]).all()
    assert r["lengths"] == [1000] * 3
    assert r["return_min"] <= r["return_mean"] <= r["return_max"]
    # argmax of a depth-0 policy is its mean, and says so
    assert cli.main(["eval", str(run), "--episodes", "3", "--mode", "argmax"]) == 0
    text = capsys.readouterr().out
    assert "mode argmax is SoftTreeMax's" in text and "ran mode mean" in text
    assert " ".join(f"{x:.2f}" for x in r["returns"]) in text


def test_eval_dm_control_runs(run, capsys):
    assert cli.main(["eval", str(run), "--backend", "dm_control", "--episodes", "1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["backend"] == "dm_control" and r["lengths"] == [1000]
    assert np.isfinite(r["return_mean"]) and 0 <= r["return_mean"] <= 1000


# -- plot ------------------------------------------------------------------------------------------


def _fake_run(run: pathlib.Path, where: pathlib.Path, seeds: int) -> pathlib.Path:
    where.mkdir(parents=True)
    shutil.copy(run / "config.yaml", where / "config.yaml")
    log = train.MetricsLog(where)
    rng = np.random.default_rng(seeds)
    for it in (1, 2, 3):
        for mode in ("mean", "sample"):
            log.write(train.eval_record(rng.uniform(0, 100 * it, (seeds, 4)), mode, it, 64 * it, 1.5 * it))
    return where


def test_plot_learning_curves(run, tmp_path, capsys):
    a = _fake_run(run, tmp_path / "a" / "run1", seeds=2)
    b = _fake_run(run, tmp_path / "b" / "run2", seeds=1)
    assert plot.labels([a, b]) == ["cartpole-balance depth=0 (run1)", "cartpole-balance depth=0 (run2)"]
    assert plot.labels([a]) == ["cartpole-balance depth=0"]
    c = plot.learning_curve(a, "time", "sample")
    assert c["seeds"] == 2 and c["x"].tolist() == [1.5, 3.0, 4.5] and (c["low"] <= c["high"]).all()
    out = tmp_path / "curves.png"
    for x in ("steps", "time"):
        assert cli.main(["plot", str(a), str(b), "--out", str(out), "--x", x]) == 0
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main(["plot", str(a)]) == 0
    assert (a / "learning_curve.png").is_file()
    assert not [p for p in tmp_path.rglob(".*")]


# -- bad input -------------------------------------------------------------------------------------


def _other_task_run(run: pathlib.Path, where: pathlib.Path) -> pathlib.Path:
    shutil.copytree(run, where)
    cfg = (where / "config.yaml").read_text().replace("cartpole-balance", "cartpole-swingup")
    (where / "config.yaml").write_text(cfg)
    return where


BAD = {
    "missing run": (["eval", "{tmp}/nope"], "does not exist"),
    "no checkpoint": (["eval", "{tmp}/empty"], "no checkpoint"),
    "no checkpoint of iteration": (["eval", "{run}", "--checkpoint", "9"], "no checkpoint of iteration 9"),
    "other task": (["eval", "{tmp}/other"], "of task 'cartpole-balance'"),
    "zero episodes": (["eval", "{run}", "--episodes", "0"], "--episodes 0"),
    "bad seed index": (["eval", "{run}", "--seed-index", "3"], "--seed-index 3"),
    "record zero episodes": (["record", "{run}", "--out", "{tmp}/r", "--episodes", "0"], "--episodes 0"),
    "record odd size": (["record", "{run}", "--out", "{tmp}/r", "--width", "65"], "--width 65"),
    "record non-empty out": (["record", "{run}", "--out", "{tmp}/full", *REC_ARGS], "not empty"),
    "record unwritable out": (["record", "{run}", "--out", "{tmp}/file/rec", *REC_ARGS], "cannot write"),
    "record bad camera": (["record", "{run}", "--out", "{tmp}/r", "--camera", "7", *REC_ARGS],
                          "--camera 7"),
    "record missing run": (["record", "{tmp}/nope", "--out", "{tmp}/r"], "does not exist"),
    "plot without evaluations": (["plot", "{run}", "--out", "{tmp}/p.png"], "no evaluations"),
    "plot unwritable out": (["plot", "{tmp}/evals", "--out", "{tmp}/file/p.png"], "does not exist"),
    "plot not a recording": (["plot", "--recording", "{tmp}/nope"], "not a recording"),
    "plot runs and recording": (["plot", "{tmp}/evals", "--recording", "{tmp}/nope"], "not both"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_a_one_line_error(case, run, tmp_path, capsys):
    args, message = BAD[case]
    (tmp_path / "empty").mkdir()
    shutil.copy(run / "config.yaml", tmp_path / "empty" / "config.yaml")
    _other_task_run(run, tmp_path / "other")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    (tmp_path / "file").write_text("not a folder")
    _fake_run(run, tmp_path / "evals", seeds=1)
    before = _files(tmp_path)
    run_files = _files(run)
    argv = [a.format(tmp=tmp_path, run=run) for a in args]
    assert cli.main(argv) == 2
    assert message in _one_line_error(capsys, argv[0])
    assert _files(tmp_path) == before  # nothing half-written, nothing removed
    assert _files(run) == run_files
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


# -- SoftTreeMax ------------------------------------------------------------------------------------

TREE = ["tree.depth=1", "tree.branching=[4]", "train.total_env_steps=64"]
TREE_STEPS = 6


@pytest.fixture(scope="module")
def tree_run(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("eval") / "tree_run"
    train.train(config.load("pendulum-swingup", overrides=TINY + TREE, preset="none"), out,
                progress=False)  # pendulum: the cheapest physics to compile a tree rollout of
    return out


def test_softtreemax_policy_records_candidates(tree_run, gl, tmp_path, capsys):
    import tasks

    task = tasks.load("pendulum-swingup")
    out = tmp_path / "tree_rec"
    args = ["--max-steps", str(TREE_STEPS), "--width", str(W), "--height", str(H), "--no-progress"]
    assert cli.main(["record", str(tree_run), "--out", str(out), "--mode", "sample", *args]) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectory.npz") as z:
        traj = {k: z[k] for k in z.files}
    assert set(record.CANDIDATE_KEYS) <= set(traj)
    K, A = 4, task.action_size
    assert traj["candidate_actions"].shape == (1, TREE_STEPS, K, A)
    assert traj["candidate_weights"].shape == (1, TREE_STEPS, K)
    assert traj["chosen_candidate"].shape == (1, TREE_STEPS)
    np.testing.assert_allclose(traj["candidate_weights"].sum(-1), 1.0, rtol=1e-5)
    assert (traj["candidate_weights"] >= 0).all()
    # mode sample executes the chosen candidate
    chosen = np.take_along_axis(traj["candidate_actions"], traj["chosen_candidate"][..., None, None],
                                axis=2)[:, :, 0]
    np.testing.assert_array_equal(traj["actions"], chosen)
    stats = summary["policy_stats"]
    assert stats["tree_edges"] == 4 + 1 and stats["physics_steps"] == 5 * task.n_substeps
    assert 0 <= stats["entropy"] <= np.log(K) + 1e-5
    assert summary["tree"]["edges"] == 4 and summary["depth"] == 1


def test_softtreemax_policy_evaluates_on_mjx_and_dm_control(tree_run, capsys):
    """In dm-control the tree is expanded from the mirrored MJX state at every step."""
    import tasks

    task, K = tasks.load("pendulum-swingup"), 4
    for backend in ("mjx", "dm_control"):
        argv = ["eval", str(tree_run), "--episodes", "1", "--backend", backend, "--json"]
        assert cli.main(argv) == 0
        r = json.loads(capsys.readouterr().out)
        assert r["lengths"] == [task.episode_length] and np.isfinite(r["return_mean"])
        assert r["policy_stats"]["physics_steps"] == 5 * task.n_substeps
        assert 0 <= r["policy_stats"]["entropy"] <= np.log(K) + 1e-5
