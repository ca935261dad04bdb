"""PPO's ratio with several log-probability parts (``ppo.ratio_clip``) and the leaf scores of the
update (``tree.update_leaf``), against hand computations in NumPy."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmax_mjx import config, policies
from stmax_mjx.normalize import RunningStats
from stmax_mjx.policies import Terms
from stmax_mjx.ppo import loss as ppo_loss
from tests.probes import ConstantReward

EPS = 0.2


class _Parts:
    """A stand-in policy whose log-probability parts are its parameters (``params["lp"]``)."""

    def terms(self, params, obs, record):
        z = jnp.zeros((), jnp.float32)
        return Terms(log_prob=params["lp"], entropy=z, bonus=z, metrics={})

    def value(self, params, obs):
        return jnp.zeros(obs.shape[0], jnp.float32)


def _numpy_pg_loss(log_ratio, adv, mode):
    def surrogate(r, a):
        return np.minimum(r * a, np.clip(r, 1 - EPS, 1 + EPS) * a)

    if mode == "joint" or log_ratio.ndim == 1:
        lr = log_ratio.sum(-1) if log_ratio.ndim == 2 else log_ratio
        return -np.mean(surrogate(np.exp(lr), adv))
    return -np.mean(np.sum(surrogate(np.exp(log_ratio), adv[:, None]), axis=-1))


@pytest.mark.parametrize("mode", ["parts", "joint"])
def test_ratio_clip_is_ppos_clipped_objective_of_the_parts_or_their_product(mode):
    rng = np.random.default_rng(0)
    B = 64
    old = rng.normal(size=(B, 2)).astype(np.float32)
    # log-ratio parts that are inside, between and beyond the clip range, singly and together
    log_ratio = rng.choice([-0.5, -0.15, -0.05, 0.0, 0.05, 0.12, 0.15, 0.5], size=(B, 2))
    adv = rng.normal(size=B).astype(np.float32)
    cfg = config.PPOConfig(clip_eps=EPS, normalize_advantages=False, ratio_clip=mode, vf_coef=0.0,
                           ent_coef=0.0)
    mb = {"obs": jnp.zeros((B, 1)), "record": None, "log_prob": jnp.asarray(old),
          "advantage": jnp.asarray(adv), "target": jnp.zeros(B)}
    params = {"lp": jnp.asarray(old + log_ratio.astype(np.float32))}
    _, metrics = jax.jit(lambda p: ppo_loss(_Parts(), p, mb, cfg))(params)
    lr = np.asarray(params["lp"]) - old  # the float32 log-ratios the loss sees
    np.testing.assert_allclose(metrics["pg_loss"], _numpy_pg_loss(lr, adv, mode), rtol=1e-5, atol=1e-6)
    other = _numpy_pg_loss(lr, adv, "joint" if mode == "parts" else "parts")
    assert abs(float(metrics["pg_loss"]) - other) > 1e-3, "the two modes must differ on these parts"
    joint = np.exp(lr.sum(-1))  # approx_kl and clip_frac: of the whole ratio in both modes
    np.testing.assert_allclose(metrics["clip_frac"], np.mean(np.abs(joint - 1) > EPS), atol=1e-6)
    np.testing.assert_allclose(metrics["approx_kl"], np.mean(joint - 1 - lr.sum(-1)), rtol=1e-4,
                               atol=1e-6)
    if mode == "joint":  # one gradient per decision: the joint ratio's, zero where it is clipped
        g = jax.grad(lambda p: ppo_loss(_Parts(), p, mb, cfg)[1]["pg_loss"])(params)["lp"]
        r = joint
        live = ~(((adv > 0) & (r > 1 + EPS)) | ((adv < 0) & (r < 1 - EPS)))
        want = np.where(live, -adv * r / B, 0.0)
        np.testing.assert_allclose(g[:, 0], want, rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(g[:, 1], want, rtol=1e-4, atol=1e-7)


def test_ratio_clip_modes_agree_on_one_part():
    rng = np.random.default_rng(1)
    B = 32
    old = rng.normal(size=B).astype(np.float32)
    mb = {"obs": jnp.zeros((B, 1)), "record": None, "log_prob": jnp.asarray(old),
          "advantage": jnp.asarray(rng.normal(size=B), jnp.float32), "target": jnp.zeros(B)}
    params = {"lp": jnp.asarray(old + rng.normal(0, 0.3, size=B).astype(np.float32))}
    out = [jax.jit(lambda p, m=m: ppo_loss(_Parts(), p, mb, config.PPOConfig(ratio_clip=m)))(params)
           for m in ("parts", "joint")]
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), out[0], out[1]))


# -- tree.update_leaf --------------------------------------------------------------------------

GAMMA, K, B2 = 0.9, 3, 2


class Walk(ConstantReward):
    """x' = x + a with reward -(x' - 0.3)^2; observation [x, a running sum of x]."""

    def step(self, state, action):
        x = state.obs[0] + action[0]
        obs = jnp.stack([x, 0.5 * state.obs[1] + x])
        return self._state(obs, -((x - 0.3) ** 2), state.step + 1, False,
                           state.step + 1 >= self.episode_length)


def _tree_policy(update_leaf, estimator):
    cfg = config.from_dict({
        "ppo": {"gamma": GAMMA, "reward_scaling": 1.0, "normalize_obs": False},
        "network": {"value_hidden": [8], "policy_hidden": [8]},
        "tree": {"depth": 2, "branching": [K, B2], "leaf": "value", "estimator": estimator,
                 "update_leaf": update_leaf, "distill_coef": 0.0},
    })
    return policies.TreePolicy(cfg, Walk())


def _moved(tree_of_arrays, key, scale=0.5):
    leaves, treedef = jax.tree.flatten(tree_of_arrays)
    keys = jax.random.split(key, len(leaves))
    return treedef.unflatten([x + scale * jax.random.normal(k, x.shape)
                              for x, k in zip(leaves, keys, strict=True)])


@pytest.mark.parametrize("estimator", ["exact", "snis"])
def test_update_leaf_acting_scores_the_leaves_with_the_acting_critic(estimator):
    """Under ``acting`` the update's log-probability does not change with the critic's parameters
    and its choice part is ``log softmax(beta gamma^-H mean (R + gamma^H W_acting))[k*]`` with the
    current beta, computed here in NumPy; under ``current`` the critic moves it."""
    out = {}
    for mode in ("current", "acting"):
        policy = _tree_policy(mode, estimator)
        task = policy.task
        params = policy.init(jax.random.key(0), jax.random.key(1))
        states = jax.vmap(task.reset)(jax.random.split(jax.random.key(2), 8))
        stats = RunningStats.create(task.obs_size)
        act = jax.jit(lambda p, s=states, pol=policy, st=stats: pol.act(p, st, s.obs, s,
                                                                         jax.random.key(3)))(params)
        terms = jax.jit(lambda p, pol=policy, a=act, s=states: pol.terms(p, s.obs, a.record).log_prob)
        moved = {**params, "critic": _moved(params["critic"], jax.random.key(4))}
        out[mode] = (np.asarray(terms(params)), np.asarray(terms(moved)), act, policy, params, terms)
    same_cur, moved_cur, act_cur, *_ = out["current"]
    same, moved, act, policy, params, terms = out["acting"]
    # the same decisions either way (same keys): only the stored leaf scores differ
    np.testing.assert_array_equal(act.record["choice"], act_cur.record["choice"])
    # at the acting parameters the two agree (to the rounding of differently batched critics)
    np.testing.assert_allclose(same, same_cur, atol=1e-6)
    assert np.abs(moved_cur - same_cur).max() > 1e-3, "current: the critic moves the ratio"
    np.testing.assert_array_equal(moved, same)  # acting: it does not
    assert "leaf_score" not in act_cur.record
    tree = act.record["tree"]
    w = np.asarray(act.record["leaf_score"])
    np.testing.assert_allclose(w, np.asarray(policy.value(params, tree.leaf_obs)), rtol=1e-6)
    if estimator == "exact":  # the choice part by hand, at a moved beta: beta still trains
        log_beta = np.float32(0.7)
        got = np.asarray(terms({**params, "log_beta": jnp.float32(log_beta),
                                "critic": _moved(params["critic"], jax.random.key(5))}))[:, 1]
        H = 2
        G = np.asarray(tree.partial_return) + np.where(np.asarray(tree.alive), GAMMA**H * w, 0.0)
        lc, valid = np.asarray(tree.leaf_candidate), np.asarray(tree.valid)
        logits = np.stack([[np.exp(log_beta) * GAMMA**-H * G[e][(lc[e] == k) & valid[e]].mean()
                            for k in range(K)] for e in range(G.shape[0])])
        logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
        want = logp[np.arange(G.shape[0]), np.asarray(act.record["choice"])]
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_update_leaf_acting_needs_the_value_leaf():
    base = {"tree": {"depth": 1, "update_leaf": "acting"}}
    config.from_dict(config.merge(base, {"tree": {"leaf": "value"}}))
    for leaf in ("learned", "value_pg"):
        with pytest.raises(config.ConfigError, match="tree.update_leaf: acting"):
            config.from_dict(config.merge(base, {"tree": {"leaf": leaf}}))
    with pytest.raises(config.ConfigError, match="ppo.ratio_clip"):
        config.from_dict({"ppo": {"ratio_clip": "both"}})


def test_ratio_study_plan_resolves_every_arm(capsys):
    """`benchmarks/ratio_study.py --plan`: 2 tasks x 6 arms, each a config that validates."""
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import ratio_study

    ratio_study.main(["--plan", "--out", "/tmp/study"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("stmax train")]
    cmds = ratio_study.commands("/tmp/study")
    assert len(lines) == len(cmds) == 12
    seen = set()
    for c in cmds:
        sets = c[c.index("--set") + 1:]
        cfg = config.load(c[2], overrides=sets, preset="cpu")
        assert cfg.tree.depth == 2 and c[c.index("--seeds") + 1] == "5"
        seen.add((cfg.task, cfg.tree.estimator, cfg.ppo.ratio_clip, cfg.tree.update_leaf))
    assert len(seen) == 12
    assert len(ratio_study.commands("/tmp/study", all_arms=True)) == 16
    # the budgets: whole iterations, evaluated at their end, and evaluation points of the committed
    # CPU learning runs at depth 2 (cartpole-swingup's end, 163,840; pendulum-swingup's 120th
    # iteration, 245,760), so that the study's defaults' arms can be read beside those runs
    bench = pathlib.Path(__file__).resolve().parents[1] / "benchmarks/results/cpu/learning-cpu-2026-12-15"
    want = {"cartpole-swingup": 163_840, "pendulum-swingup": 245_760}
    for c in cmds:
        cfg = config.load(c[2], overrides=c[c.index("--set") + 1:], preset="cpu")
        n = cfg.num_iterations * cfg.batch_size
        assert n == cfg.train.total_env_steps == want[cfg.task], c
        assert cfg.num_iterations % cfg.eval.every == 0 and cfg.train.checkpoint_every == cfg.eval.every
        rows = (json.loads(line) for line in (bench / f"{cfg.task}-depth2" / "metrics.jsonl").open())
        assert n in {r["env_steps"] for r in rows if r["kind"] == "eval"}, c


def test_ratio_study_report_against_hand_worked_iqm_and_improvement(tmp_path):
    """`ratio_study.py --report` on synthetic run folders: per arm the IQM of the per-seed returns
    at the budget (its last evaluation within it; 5 seeds: the mean of the middle 3) and P(arm >
    defaults' arm of its estimator) (the share of seed pairs where the arm is higher, ties half),
    worked out by hand; a run cut before its end is not "complete"; an arm's interval that
    excludes the defaults' is "separated"."""
    import pathlib
    import sys

    import yaml

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import ratio_study

    finals = {("parts", "current"): [10.0, 50.0, 20.0, 40.0, 30.0],   # IQM 30
              ("joint", "current"): [60.0, 70.0, 80.0, 90.0, 1000.0],   # IQM 80, above every seed
              ("parts", "acting"): [5.0, 15.0, 25.0, 35.0, 45.0]}       # IQM 25
    for (clip, leaf), final in finals.items():
        arm = {"estimator": "exact", "ratio_clip": clip, "update_leaf": leaf}
        d = ratio_study.run_dir(tmp_path, "pendulum-swingup", arm)
        d.mkdir(parents=True)
        (d / "config.yaml").write_text(yaml.safe_dump({
            "task": "pendulum-swingup", "tree": {"depth": 2, "branching": [8, 2], "estimator": "exact"},
            "ppo": {"ratio_clip": clip}, "train": {"num_seeds": 5}}))
        rows = [{"kind": "eval", "mode": "mean", "env_steps": s, "time": 1.0,
                 "per_seed_mean": final if s == 2000 else [-1e6] * 5} for s in (1000, 2000, 3000)]
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        if leaf == "current":
            (d / "summary.json").write_text(json.dumps({"complete": True, "device": "cpu"}))
    assert ratio_study.report(tmp_path, ("pendulum-swingup",), False, reps=50)["tasks"] == {
        "pendulum-swingup": []}  # none has reached the study's budget
    doc = ratio_study.report(tmp_path, ("pendulum-swingup",), False, reps=200, steps=2500)
    rows = {(r["ratio_clip"], r["update_leaf"]): r for r in doc["tasks"]["pendulum-swingup"]}
    assert set(rows) == set(finals)
    assert rows["parts", "current"]["iqm"][0] == pytest.approx(30.0)
    assert rows["joint", "current"]["iqm"][0] == pytest.approx(80.0)
    assert rows["parts", "acting"]["iqm"][0] == pytest.approx(25.0)
    assert "vs_defaults" not in rows["parts", "current"]
    joint = rows["joint", "current"]["vs_defaults"]
    assert joint["p_improvement"][0] == pytest.approx(1.0) and joint["separated"]
    # 5, 15, 25, 35, 45 against 10 ... 50: above 0, 1, 2, 3 and 4 of the 5 defaults' seeds
    acting = rows["parts", "acting"]["vs_defaults"]
    assert acting["p_improvement"][0] == pytest.approx(10 / 25) and not acting["separated"]
    assert not rows["parts", "acting"]["complete"] and rows["joint", "current"]["complete"]
    assert rows["joint", "current"]["env_steps"] == 2000  # the last evaluation within the budget
    assert rows["joint", "current"]["trained_env_steps"] == 3000
    assert "P(arm > parts, current)" in ratio_study.format_report(doc)
