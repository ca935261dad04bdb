"""`stmax eval --policy proposal`: a tree run's proposal alone, without the tree.

The run directory is a depth-1 config with a checkpoint of its initial state (no training needed:
the actor's parameters are what the proposal acts with). The MJX evaluation of its proposal's mean
is compared with a Python loop that applies the actor network's squashed mean to the normalised
observation and steps the task, from the same reset states; the dm-control backend runs it without
mirroring any MJX state, and neither reports tree statistics.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from stmax_mjx import checkpoint, cli, config, evaluate, networks, train
from stmax_mjx.ppo import PPO

TREE = ["env.num_envs=4", "env.reset_pool=8", "network.policy_hidden=[8]", "network.value_hidden=[8]",
        "tree.depth=1", "tree.branching=[4]", "eval.every=0", "train.num_seeds=2"]


@pytest.fixture(scope="module")
def tree_dir(tmp_path_factory):
    cfg = config.load("pendulum-swingup", overrides=TREE, preset="none")
    out = tmp_path_factory.mktemp("tree_free") / "run"
    out.mkdir()
    (out / "config.yaml").write_text(config.dump(cfg))
    ts = jax.jit(jax.vmap(PPO(cfg).init))(train.seed_keys(cfg))
    # a normaliser far from the identity, so that a policy ignoring it acts differently
    ts = ts.replace(obs_stats=ts.obs_stats.replace(mean=ts.obs_stats.mean + 0.3,
                                                   var=ts.obs_stats.var * 2.0 + 0.5))
    checkpoint.save(out / "checkpoints", 0, ts, {"task": cfg.task, "num_seeds": 2, "num_envs": 4,
                                                 "env_steps": 0, "time": 0.0}, keep=1)
    return out


def test_proposal_alone_evaluates_as_a_loop_over_its_mean(tree_dir):
    policy = evaluate.load_policy(tree_dir, seed_index=1, tree_free=True)
    assert policy.depth == 1 and not policy.needs_state
    r = evaluate.evaluate_mjx(policy, episodes=2, mode="mean", seed=3)
    assert "policy_stats" not in r and r["tree_free"]
    task, params = policy.task, policy.params
    step = jax.jit(task.step)
    actor = policy.model.actor

    @jax.jit
    def mean_action(obs):
        x = params["obs_stats"].normalize(obs)
        mu, _ = actor.apply(params["net"]["actor"], x)
        return networks.squash(mu, task.action_low, task.action_high)

    for ep, key in enumerate(evaluate.episode_keys(3, 2)):
        state = task.reset(jax.random.split(key)[0])
        total = 0.0
        for _ in range(task.episode_length):
            state = step(state, mean_action(state.obs))
            total += float(state.reward)
        np.testing.assert_allclose(r["returns"][ep], total, rtol=1e-4, atol=1e-3)
    assert evaluate.load_policy(tree_dir).needs_state  # the run's own policy is the tree


def test_proposal_alone_in_dm_control_and_the_cli(tree_dir, capsys):
    argv = ["eval", str(tree_dir), "--policy", "proposal", "--backend", "dm_control", "--episodes", "1",
            "--json"]
    assert cli.main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["tree_free"] and r["backend"] == "dm_control" and "policy_stats" not in r
    assert r["lengths"] == [1000] and np.isfinite(r["return_mean"])
    assert cli.main(["eval", str(tree_dir), "--policy", "proposal", "--mode", "argmax",
                     "--episodes", "1"]) == 0
    text = capsys.readouterr().out
    assert "the proposal alone (tree-free)" in text and "ran mode mean" in text
    with pytest.raises(SystemExit):
        cli.main(["eval", str(tree_dir), "--policy", "tree"])
    assert "--policy: invalid choice: 'tree'" in capsys.readouterr().err



def test_a_tree_without_its_mjx_state_says_what_the_dm_control_backend_does(tree_dir):
    tree = evaluate.load_policy(tree_dir)
    act = tree.act_fn("mean")
    with pytest.raises(evaluate.EvalError, match="dm_control backend mirrors dm-control's physics"):
        act(tree.params, np.zeros(tree.task.obs_size, np.float32), jax.random.key(0))
    result = {"task": "t", "depth": 1, "iteration": 0, "env_steps": 0, "seed_index": 0,
              "backend": "dm_control", "mode": "mean", "episodes": 1, "episode_length": 2,
              "return_mean": 1.0, "return_std": 0.0, "return_min": 1.0, "return_max": 1.0,
              "returns": [1.0], "wall_time_s": 0.0, "tree_expansion": evaluate.DM_CONTROL_TREE}
    assert "tree: the tree is expanded on MJX" in evaluate.format_result(result)
