"""`stmax eval`, `stmax record` and `stmax plot` on CPU, from one tiny run trained in the module.

The recordings are replayed in dm-control, and the MJX and dm-control evaluations compared, at the
bottom of the module. The rendering tests need a headless OpenGL backend (``MUJOCO_GL=egl`` with
Mesa's EGL, see docs/evaluation.md); they are skipped, with the reason, where none can be made to work.
"""

from __future__ import annotations

import functools
import json
import os
import pathlib
import shutil

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported, where this module is first

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from stmax_mjx import cli, config, evaluate, plot, record, train  # noqa: E402
from tasks.base import DIVERGENCE_STEPS  # noqa: E402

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
def recorded(request, gl, tmp_path_factory):
    """``recorded(depth, mode)``: the folder `stmax record` wrote in ``mode`` for the depth-0 run
    (``STEPS`` steps) or the depth-1 `tree_run` (``TREE_STEPS`` steps from near upright), recorded once
    per module."""
    done: dict[tuple[int, str], pathlib.Path] = {}

    def get(depth: int, mode: str) -> pathlib.Path:
        if (depth, mode) not in done:
            run_dir = request.getfixturevalue("run" if depth == 0 else "tree_run")
            out = tmp_path_factory.mktemp("rec") / f"depth{depth}-{mode}"
            args = REC_ARGS if depth == 0 else [*TREE_REC_ARGS, "--seed", str(_seed_starting_near_upright())]
            assert cli.main(["record", str(run_dir), "--out", str(out), "--mode", mode, *args]) == 0
            done[depth, mode] = out
        return done[depth, mode]

    return get


@pytest.fixture(scope="module")
def recording(recorded) -> pathlib.Path:
    return recorded(0, "mean")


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
    assert cli.main(["eval", str(run), "--episodes", str(EVAL_EPISODES["mjx"]), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    n = EVAL_EPISODES["mjx"]  # the episodes of the agreement test below: one compile
    assert r["backend"] == "mjx" and r["mode"] == "mean" and r["episodes"] == n
    assert len(r["returns"]) == n and np.isfinite(r["returns"]).all()
    assert r["lengths"] == [1000] * n
    assert r["return_min"] <= r["return_mean"] <= r["return_max"]
    # argmax of a depth-0 policy is its mean, and says so
    assert cli.main(["eval", str(run), "--episodes", str(n), "--mode", "argmax"]) == 0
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
    "eval tree: another key": (["eval", "{run}", "--set", "task=walker-walk"], "only tree.* keys"),
    "eval tree: beta 0": (["eval", "{run}", "--set", "tree.depth=1", "tree.beta_init=0"],
                          "tree.beta_init: must be > 0"),
    "eval tree: edge steps 0": (["eval", "{run}", "--set", "tree.depth=1", "tree.edge_steps=0"],
                                "tree.edge_steps: must be > 0"),
    "eval tree: learned leaf": (["eval", "{run}", "--set", "tree.depth=1", "tree.leaf=learned"],
                                "no learned leaf head"),
    "eval tree: proposal": (["eval", "{run}", "--policy", "proposal", "--set", "tree.depth=1"],
                            "takes no --set"),
    "eval tree: memory": (["eval", "{run}", "--episodes", "512", "--set", "tree.depth=3",
                           "tree.branching=[256,64,64]"], "at evaluation (512 episode(s) at once)"),
    "record tree: memory": (["record", "{run}", "--out", "{tmp}/r", "--episodes", "512", "--set",
                             "tree.depth=3", "tree.branching=[256,64,64]"], "at evaluation"),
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
TREE_STEPS = 3 * DIVERGENCE_STEPS
TREE_REC_ARGS = ["--max-steps", str(TREE_STEPS), "--width", str(W), "--height", str(H), "--no-progress"]


@functools.cache
def _seed_starting_near_upright(low_deg: float = 1.5, high_deg: float = 4.0) -> int:
    """The first ``stmax record --seed`` whose episode starts with the pendulum 1.5-4 degrees from
    upright: rewarded steps, then the pole falls (pendulum-swingup's reward is 0 elsewhere). The
    recorder resets each episode from the first half of its `evaluate.episode_keys` key; were that
    to change, the replay test reports recorded rewards that hardly vary."""
    import jax
    import jax.numpy as jnp

    import tasks

    task = tasks.load("pendulum-swingup")
    seeds = jnp.arange(2000)

    def cos_from_upright(seed):
        k_reset, _ = jax.random.split(evaluate.episode_keys(seed, 1)[0])
        return task.reset(k_reset).obs[0]  # the pole's vertical orientation, cos(angle)

    c = np.asarray(jax.jit(jax.vmap(cos_from_upright))(seeds))
    ok = np.flatnonzero((c < np.cos(np.deg2rad(low_deg))) & (c > np.cos(np.deg2rad(high_deg))))
    assert ok.size, "no seed starts the pendulum near upright"
    return int(seeds[ok[0]])


@pytest.fixture(scope="module")
def tree_run(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("eval") / "tree_run"
    train.train(config.load("pendulum-swingup", overrides=TINY + TREE, preset="none"), out,
                progress=False)  # pendulum: the cheapest physics to compile a tree rollout of
    return out


def test_softtreemax_policy_records_candidates(recorded):
    import tasks

    task = tasks.load("pendulum-swingup")
    out = recorded(1, "sample")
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
    assert stats["task_steps"] == 4 + 1 and stats["physics_steps"] == 5 * task.n_substeps
    assert 0 <= stats["entropy"] <= np.log(K) + 1e-5
    assert summary["tree"]["edges"] == 4 and summary["depth"] == 1


def test_tree_at_evaluation_takes_the_runs_parameters(run, tree_run):
    """``--set tree.*`` at evaluation: on a tree run with its own shape it is the run's policy
    (its learned beta included), beta_init overrides beta, and on a depth-0 run the actor is the
    proposal and the critic the leaf (the same arrays)."""
    import jax

    same = evaluate.load_policy(tree_run, tree=["tree.depth=1"])
    own = evaluate.load_policy(tree_run)
    assert same.cfg == own.cfg and same.depth == 1
    for a, b in zip(jax.tree.leaves(same.params), jax.tree.leaves(own.params), strict=True):
        np.testing.assert_array_equal(a, b)
    hot = evaluate.load_policy(tree_run, tree=["tree.beta_init=0.5"])
    np.testing.assert_allclose(np.exp(hot.params["net"]["log_beta"]), 0.5, rtol=1e-6)
    ppo = evaluate.load_policy(run)
    tree = evaluate.load_policy(run, tree=["tree.depth=1", "tree.branching=[3]", "tree.edge_steps=2"])
    assert tree.run_cfg.tree.depth == 0 and tree.depth == 1 and tree.needs_state
    assert set(tree.params["net"]) == {"actor", "critic", "log_beta"}
    for part in ("actor", "critic"):
        for a, b in zip(jax.tree.leaves(tree.params["net"][part]),
                        jax.tree.leaves(ppo.params["net"][part]), strict=True):
            np.testing.assert_array_equal(a, b)
    assert float(tree.params["net"]["log_beta"]) == 0.0  # tree.beta_init's default, 1
    d = tree.describe()
    assert d["tree_at_eval"] == ["tree.depth=1", "tree.branching=[3]", "tree.edge_steps=2"]
    assert d["run_depth"] == 0 and d["task_steps_per_decision"] == 3 * 2 + 1


def test_softtreemax_policy_evaluates_on_mjx_and_dm_control(tree_run, capsys):
    """In dm-control the tree is expanded from the mirrored MJX state at every step."""
    import tasks

    task, K = tasks.load("pendulum-swingup"), 4
    first = None
    for backend in ("mjx", "dm_control"):
        argv = ["eval", str(tree_run), "--episodes", "1", "--backend", backend, "--json"]
        assert cli.main(argv) == 0
        r = json.loads(capsys.readouterr().out)
        first = first or r
        assert r["lengths"] == [task.episode_length] and np.isfinite(r["return_mean"])
        assert ("tree_expansion" in r) == (backend == "dm_control")  # the output says where it ran
        assert r["policy_stats"]["physics_steps"] == 5 * task.n_substeps
        assert 0 <= r["policy_stats"]["entropy"] <= np.log(K) + 1e-5
    # the run's own shape given at evaluation is the run's policy: the same episodes
    assert cli.main(["eval", str(tree_run), "--episodes", "1", "--json", "--set", "tree.depth=1"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["returns"] == first["returns"] and again["task_steps_per_decision"] == K + 1


# -- recordings and evaluations against dm-control ----------------------------------------------------
#
# `Task.divergence_tolerance` bounds the divergence of MJX from dm-control after DIVERGENCE_STEPS agent
# steps from one state under the same actions: the maximum over entries of |mjx - dm| / (1 + |dm|).
# Beyond that horizon the two diverge further (chaotically over an episode), so a recording is replayed
# in windows of DIVERGENCE_STEPS steps, each from the recorded state at its start (the first from the
# recorded initial state): every recorded step is checked, within the horizon the tolerance is for.

# Rewards: the states agree to within divergence_tolerance (< 1e-6 here) and these tasks' rewards are
# smooth with slopes of order one in the state (pendulum's is a step, not crossed this close), so the
# rewards agree to float32 rounding (6e-8 at 1) plus that: 1e-6.
REWARD_ATOL = 1e-6


def _divergence(mjx, dm) -> float:
    dm = np.asarray(dm, np.float64)
    return float(np.max(np.abs(np.asarray(mjx, np.float64) - dm) / (1 + np.abs(dm))))


def _replay_in_dm_control(task, traj: dict[str, np.ndarray], ep: int = 0) -> dict[str, float]:
    """Worst divergence of the recorded observations, qpos, qvel (and act) from dm-control's under the
    recorded actions, window by window, and the worst absolute error of the rewards. The tasks
    replayed here keep no task state outside qpos/qvel (no targets)."""
    from dm_control.rl.control import flatten_observation

    env = task.dm_control_env(seed=0)
    env.reset()
    physics = env.physics
    length = int(traj["lengths"][ep])
    worst = {"observations": 0.0, "qpos": 0.0, "qvel": 0.0, "reward": 0.0}
    for start in range(0, length, DIVERGENCE_STEPS):
        with physics.reset_context():
            physics.data.qpos[:] = traj["qpos"][ep, start]
            physics.data.qvel[:] = traj["qvel"][ep, start]
            if "act" in traj:
                physics.data.act[:] = traj["act"][ep, start]
        obs = flatten_observation(env.task.get_observation(physics))["observations"]
        worst["observations"] = max(worst["observations"],
                                    _divergence(traj["observations"][ep, start], obs))
        for t in range(start, min(start + DIVERGENCE_STEPS, length)):
            ts = env.step(traj["actions"][ep, t])
            for k in ("qpos", "qvel", "act"):
                if k in traj:
                    now = _divergence(traj[k][ep, t + 1], getattr(physics.data, k))
                    worst[k] = max(worst.get(k, 0.0), now)
            if t + 1 < length:  # the observation the next action was chosen at
                obs = flatten_observation(ts.observation)["observations"]
                worst["observations"] = max(worst["observations"],
                                            _divergence(traj["observations"][ep, t + 1], obs))
            worst["reward"] = max(worst["reward"], abs(float(traj["rewards"][ep, t]) - ts.reward))
    return worst


def _trajectory(folder: pathlib.Path) -> dict[str, np.ndarray]:
    with np.load(folder / "trajectory.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("mode", evaluate.MODES)
@pytest.mark.parametrize("depth", [0, 1])
def test_recording_replays_in_dm_control(recorded, depth, mode):
    """`stmax record`'s trajectory.npz: dm-control, driven by the recorded actions from the recorded
    states, passes through the recorded states, observations and rewards."""
    import tasks

    folder = recorded(depth, mode)
    summary = json.loads((folder / "summary.json").read_text())
    task = tasks.load(summary["task"])
    traj = _trajectory(folder)
    assert summary["depth"] == depth and summary["mode_requested"] == mode
    assert traj["lengths"].tolist() == [STEPS if depth == 0 else TREE_STEPS]
    rewards = traj["rewards"][0]
    # successive rewards differ by more than the tolerance: a reward of another step would show
    assert np.abs(np.diff(rewards)).max() > 10 * REWARD_ATOL, f"rewards hardly vary: {rewards}"
    worst = _replay_in_dm_control(task, traj)
    tol = task.divergence_tolerance
    reward = worst.pop("reward")
    assert reward <= REWARD_ATOL, f"{task.name} mode {mode}: rewards differ by {reward:.2e}"
    for k, v in worst.items():
        assert v <= tol, f"{task.name} mode {mode}: {k} diverge by {v:.2e} (tolerance {tol})"


def test_recorded_modes_are_different_executions(recorded):
    """Each mode runs its own policy: a tree's mean, argmax and sample act differently from the same
    start; a Gaussian policy's argmax is its mean, recorded as such."""
    actions = {(d, m): _trajectory(recorded(d, m))["actions"] for d in (0, 1) for m in evaluate.MODES}
    for depth in (0, 1):
        np.testing.assert_array_equal(_trajectory(recorded(depth, "mean"))["qpos"][:, 0],
                                      _trajectory(recorded(depth, "sample"))["qpos"][:, 0])
    np.testing.assert_array_equal(actions[0, "argmax"], actions[0, "mean"])
    assert json.loads((recorded(0, "argmax") / "summary.json").read_text())["mode"] == "mean"
    for a, b in [((0, "mean"), (0, "sample")), ((1, "mean"), (1, "argmax")), ((1, "mean"), (1, "sample")),
                 ((1, "argmax"), (1, "sample"))]:
        assert np.abs(actions[a] - actions[b]).max() > 1e-3, (a, b)


EVAL_EPISODES = {"mjx": 64, "dm_control": 12}
Z_MAX = 3.0  # |difference of the means| / its standard error


@pytest.mark.parametrize("mode", ["mean", "sample"])
def test_eval_mjx_and_dm_control_agree_within_standard_errors(run, mode, capsys):
    """`stmax eval` on MJX and with ``--backend dm_control`` estimate the same expected return of the
    policy: the difference of their means is within Z_MAX standard errors (Welch). The depth-0 run's
    returns spread (over initial states, and over the action noise in mode sample); the check fails
    for gross errors of either backend, e.g. the observation's entries in the wrong order, or the
    same action noise at every step. This barely trained policy's return depends little on its
    feedback, so small errors do not show here: the replays above are the exact check."""
    stats = {}
    for backend, n in EVAL_EPISODES.items():
        argv = ["eval", str(run), "--episodes", str(n), "--mode", mode, "--backend", backend, "--json"]
        assert cli.main(argv) == 0
        r = np.asarray(json.loads(capsys.readouterr().out)["returns"])
        assert len(r) == n and r.std() > 10, f"{backend}: returns without spread {r}"
        stats[backend] = (r.mean(), r.var(ddof=1) / n)
    (m1, v1), (m2, v2) = stats.values()
    z = abs(m1 - m2) / np.sqrt(v1 + v2)
    assert z < Z_MAX, f"mode {mode}: MJX {m1:.1f} vs dm-control {m2:.1f}, {z:.1f} standard errors apart"


def test_corrupt_newest_checkpoint_falls_back_with_a_warning(run, tmp_path, capsys):
    """`stmax eval` and `stmax export` on a run whose newest checkpoint is corrupt: one warning line
    naming it and the one used, the newest valid one evaluated; the compile said on stderr, stdout
    only the JSON. An explicit --checkpoint of the corrupt one stays an error."""
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    *_, good, bad = sorted((copy / "checkpoints").glob("ckpt_*.msgpack"))
    bad.write_bytes(b"\x93garbage" * 10)
    n = str(EVAL_EPISODES["mjx"])  # the compiled rollout of the tests above
    assert cli.main(["eval", str(copy), "--episodes", n, "--json"]) == 0
    out, err = capsys.readouterr()
    r = json.loads(out)  # stdout holds only the JSON
    assert r["checkpoint"] == str(good) and r["iteration"] == int(good.stem.split("_")[1])
    warning, compiling, compiled = err.strip().splitlines()
    assert warning.startswith(f"warning: checkpoint {bad} (") and warning.endswith(
        f") is unreadable; using {good}")
    assert compiling == "compiling the evaluation rollout..."
    assert compiled.startswith("compiled and ran the evaluation rollout in ") and compiled.endswith(" s")
    assert cli.main(["export", str(copy), "--out", str(tmp_path / "p.npz")]) == 0
    out, err = capsys.readouterr()
    assert err.strip().splitlines() == [warning] and f"checkpoint {r['iteration']}," in out
    it = int(bad.stem.split("_")[1])
    assert cli.main(["eval", str(copy), "--checkpoint", str(it), "--episodes", "2"]) == 2
    assert "is corrupt" in _one_line_error(capsys, "eval")
