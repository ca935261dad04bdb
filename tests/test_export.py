"""`stmax export` and `stmax_mjx.exported`: a run's proposal in one file, acting without the run.

The run is a depth-1 tree config on cartpole-swingup with a checkpoint of its initial state, its
actor's output layer scaled up (so that the proposal's mean spreads over the action box instead of
sitting at its middle) and a normaliser far from the identity. The references are the project's own
tree-free evaluation of that run: `evaluate.evaluate_mjx` (what `stmax eval RUN --policy proposal`
prints), the actions `stmax record --policy proposal` stores (`evaluate.rollout_fn`), the proposal's
samples through `Policy.act_fn`, and `evaluate.evaluate_dm_control` for the docs' dm-control loop.
"""

from __future__ import annotations

import json
import pathlib
import re
import shutil
import subprocess
import sys
import zipfile

import jax
import numpy as np
import pytest

from stmax_mjx import checkpoint, cli, config, evaluate, exported, train
from stmax_mjx.ppo import PPO, episode_returns

ROOT = pathlib.Path(__file__).resolve().parents[1]
TREE = ["env.num_envs=4", "env.reset_pool=8", "network.policy_hidden=[8]", "network.value_hidden=[8]",
        "tree.depth=1", "tree.branching=[4]", "eval.every=0", "train.num_seeds=2"]
SEED, EPISODES = 3, 2


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    cfg = config.load("cartpole-swingup", overrides=TREE, preset="none")
    out = tmp_path_factory.mktemp("export") / "run"
    out.mkdir()
    (out / "config.yaml").write_text(config.dump(cfg))
    ts = jax.jit(jax.vmap(PPO(cfg).init))(train.seed_keys(cfg))
    params = ts.params
    last = params["actor"]["params"]["MLP_0"]["Dense_1"]
    params["actor"]["params"]["MLP_0"]["Dense_1"] = {**last, "kernel": last["kernel"] * 300.0}
    ts = ts.replace(params=params, obs_stats=ts.obs_stats.replace(mean=ts.obs_stats.mean + 0.3,
                                                                  var=ts.obs_stats.var * 2.0 + 0.5))
    checkpoint.save(out / "checkpoints", 0, ts, {"task": cfg.task, "num_seeds": 2, "num_envs": 4,
                                                 "env_steps": 0, "time": 0.0}, keep=1)
    return out


@pytest.fixture(scope="module")
def policy_file(run_dir):
    path = run_dir.parent / "policy.npz"
    assert cli.main(["export", str(run_dir), "--out", str(path), "--seed-index", "1"]) == 0
    return path


@pytest.fixture(scope="module")
def proposal(run_dir):
    return evaluate.load_policy(run_dir, seed_index=1, tree_free=True)


def _rollout(loaded: exported.ExportedPolicy, steps: int):
    """Episodes of `evaluate.episode_keys` driven by the loaded file: resets, keys and the step
    loop as `evaluate.rollout_fn` lays them out, the action from ``loaded.act_fn``."""
    import tasks

    task = tasks.load(loaded.task)

    def episode(params, key):
        k_reset, k_act = jax.random.split(key)

        def policy_step(state, k):
            return loaded.act_fn(params, state.obs), {}

        ret, _, actions = episode_returns(policy_step, task.step, task.reset(k_reset),
                                          jax.random.split(k_act, steps),
                                          lambda s, a, n, e, r: a)
        return ret, actions

    return jax.device_get(jax.jit(jax.vmap(episode, in_axes=(None, 0)))(
        loaded.params, evaluate.episode_keys(SEED, EPISODES)))


def test_loaded_file_reproduces_eval_of_the_proposal_exactly(policy_file, proposal):
    loaded = exported.load(policy_file)
    assert loaded.task == "cartpole-swingup" and loaded.header["depth"] == 1
    assert loaded.header["seed_index"] == 1 and loaded.header["version"] == exported.VERSION
    r = evaluate.evaluate_mjx(proposal, episodes=EPISODES, mode="mean", seed=SEED)
    steps = proposal.task.episode_length
    returns, actions = _rollout(loaded, steps)
    np.testing.assert_array_equal(returns, np.asarray(r["returns"], np.float32))
    recorded = jax.device_get(evaluate.rollout_fn(proposal, "mean", steps, collect=True)(
        proposal.params, evaluate.episode_keys(SEED, EPISODES)))
    # the recorder's program (it also collects observations) is compiled apart from the evaluation's:
    # XLA may round its float32 dots and physics differently (by an ulp), which the episode carries
    np.testing.assert_allclose(actions, recorded["actions"], rtol=0, atol=1e-4)
    # the actions spread over the box: a policy that ignored the actor or the normaliser would differ
    assert np.ptp(actions) > 0.5 and np.ptp(returns) > 0
    # the NumPy entry point, one observation or a batch, at the recorded observations: the same
    # actions to float32 rounding (XLA's dot differs with the batch's shape; the docs' test below
    # checks it bit for bit against the dm-control evaluation, which acts on one observation too)
    obs = recorded["observations"][0, :50]
    np.testing.assert_allclose(loaded.act(obs), recorded["actions"][0, :50], rtol=0, atol=1e-6)
    np.testing.assert_allclose(loaded.act(obs[7]), recorded["actions"][0, 7], rtol=0, atol=1e-6)


def test_sampling_matches_the_proposal_samples(policy_file, proposal):
    loaded = exported.load(policy_file)
    act = jax.jit(proposal.act_fn("sample"))
    obs = np.linspace(-1.0, 1.0, 3 * loaded.obs_size, dtype=np.float32).reshape(3, -1)
    for i, key in enumerate(jax.random.split(jax.random.key(5), 4)):
        want, _ = act(proposal.params, obs[i % 3], key)
        np.testing.assert_allclose(loaded.act(obs[i % 3], key), np.asarray(want), rtol=1e-6, atol=1e-7)
    mean = loaded.act(obs[0])
    samples = np.stack([loaded.act(obs[0], k) for k in jax.random.split(jax.random.key(6), 8)])
    assert np.all(samples != mean) and np.all(np.abs(samples) <= 1.0)


def test_loader_needs_neither_the_project_nor_flax():
    code = ("import sys; from stmax_mjx import exported; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('tasks', 'flax', 'mujoco', "
            "'yaml') or m in ('stmax_mjx.config', 'stmax_mjx.networks', 'stmax_mjx.train')); "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _doc_blocks() -> list[str]:
    text = (ROOT / "docs" / "deployment.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, re.S)


def test_docs_examples_run_as_written(policy_file, proposal, tmp_path, monkeypatch, capsys):
    blocks = _doc_blocks()
    assert len(blocks) == 2
    shutil.copy(policy_file, tmp_path / "policy.npz")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    for code in blocks:
        exec(compile(code, "docs/deployment.md", "exec"), scope)
    assert scope["batch"].shape == (8, 1)
    want = evaluate.evaluate_dm_control(proposal, episodes=1, mode="mean", seed=0)
    assert scope["total"] == want["returns"][0]
    assert f"cartpole-swingup: return {want['returns'][0]:.1f}" in capsys.readouterr().out


def test_export_refuses_to_overwrite_without_force(run_dir, policy_file, tmp_path, capsys):
    target = tmp_path / "p.npz"
    target.write_bytes(b"keep me")
    assert cli.main(["export", str(run_dir), "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists; pass --force" in err and target.read_bytes() == b"keep me"
    assert cli.main(["export", str(run_dir), "--out", str(target), "--force"]) == 0
    assert exported.load(target).header["seed_index"] == 0
    assert cli.main(["export", str(run_dir), "--out", str(tmp_path / "no" / "p.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "q.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "q.npz").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.npz"]  # no temporary file left


def _rewrite(src: pathlib.Path, dst: pathlib.Path, header=None, drop=()):
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files if k not in drop}
    if header is not None:
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    with open(dst, "wb") as f:
        np.savez(f, **arrays)
    return dst


def test_corrupt_foreign_and_wrong_version_files_are_refused(policy_file, tmp_path):
    head = exported.load(policy_file).header
    raw = policy_file.read_bytes()
    cases = {
        "random": (b"\x00\x01garbage" * 50, "is not a stmax policy file or is corrupt"),
        "truncated": (raw[: len(raw) // 2], "is not a stmax policy file or is corrupt"),
        "text": (b"task: cartpole-swingup\n", "is not a stmax policy file or is corrupt"),
    }
    for name, (data, message) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(exported.ExportError, match=message):
            exported.load(tmp_path / name)
    # a damaged array inside the archive fails the zip's CRC check
    with zipfile.ZipFile(policy_file) as z:
        size = z.getinfo("layer0/kernel.npy").file_size
    start = raw.index(b"\x93NUMPY", raw.index(b"layer0/kernel.npy"))  # the member's data
    flipped = bytearray(raw)
    flipped[start + size - 3] ^= 0xFF  # a byte of the last kernel entry
    (tmp_path / "flipped.npz").write_bytes(bytes(flipped))
    with pytest.raises(exported.ExportError, match="corrupt"):
        exported.load(tmp_path / "flipped.npz")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, weights=np.zeros(3))
    with pytest.raises(exported.ExportError, match="an .npz archive without a header"):
        exported.load(foreign)
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(exported.ExportError, match="a single .npy array"):
        exported.load(tmp_path / "single.npy")
    other = _rewrite(policy_file, tmp_path / "other.npz", {**head, "format": "brax-policy"})
    with pytest.raises(exported.ExportError, match="its header names format 'brax-policy'"):
        exported.load(other)
    newer = _rewrite(policy_file, tmp_path / "v2.npz", {**head, "version": 2})
    with pytest.raises(exported.ExportError, match="format version 2; this loader reads version 1"):
        exported.load(newer)
    missing = _rewrite(policy_file, tmp_path / "missing.npz", drop=("layer1/bias",))
    with pytest.raises(exported.ExportError, match="no array 'layer1/bias'"):
        exported.load(missing)
    with pytest.raises(exported.ExportError, match="no such file"):
        exported.load(tmp_path / "absent.npz")
    with pytest.raises(exported.ExportError, match=r"expected \(5,\) or \(N, 5\)"):
        exported.load(policy_file).act(np.zeros(4))
