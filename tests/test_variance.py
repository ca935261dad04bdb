"""`stmax_mjx.variance` against closed forms, and its input checks.

The probe: a one-step bandit whose reward is linear in the pre-squash action u, ``r = b + w . u``,
and a Gaussian policy ``u ~ N(mu, sigma^2 I)`` whose only parameters are the mean (the critic is 0,
so an advantage is the reward). The score-function estimate of one transition is
``s = (u - mu) / sigma^2 * r = eps / sigma * (m + sigma w . eps)`` with ``eps ~ N(0, I)`` and
``m = b + w . mu``, so

    E s = w,    Cov s = (m^2 / sigma^2 + |w|^2) I + w w^T,

and a batch of n transitions (the gradient of ``-mean(log pi * A)``, of opposite sign) has
``|E g|^2 = |w|^2`` and ``tr Cov g = (D (m^2 / sigma^2 + |w|^2) + |w|^2) / n``. The measurement runs
the library's own rollout (`PPO.collect`, GAE, `variance.pg_loss`) through `variance.Measurement`.
"""

from __future__ import annotations

import functools
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmax_mjx import checkpoint, cli, config, policies, variance
from stmax_mjx.normalize import RunningStats
from stmax_mjx.ppo import PPO
from tests.probes import Bandit

D = 2
MU = np.array([0.3, -0.2], np.float32)
SIGMA = 0.5
W = np.array([0.8, -0.5], np.float32)
B0 = 0.6
ENVS, STEPS = 16, 8  # n = 128 transitions per batch
BATCHES = 64
REPLICATES = 400  # independent measurements, as vmapped "seeds" of the same parameters


class LinearBandit(Bandit):
    """Reward ``b + w . u`` of the pre-squash action ``u = atanh(a)`` in the box [-1, 1]^D."""

    action_size = D
    action_low = -np.ones(D, np.float32)
    action_high = np.ones(D, np.float32)

    def step(self, state, action):
        u = jnp.arctanh(jnp.clip(action, -1 + 1e-7, 1 - 1e-7))
        return self._state(state.obs, B0 + jnp.dot(u, W), state.step + 1, True, False)


def truth(scale: float = 1.0) -> dict[str, float]:
    n = ENVS * STEPS
    m = B0 + float(W @ MU)
    w2 = float(W @ W)
    var = scale**2 * (D * (m**2 / SIGMA**2 + w2) + w2) / n
    return {"variance": var, "signal": scale**2 * w2, "normalized_variance": var / (scale**2 * w2)}


@functools.cache
def measurement(scale: float = 1.0) -> variance.Measurement:
    cfg = config.from_dict({"env": {"num_envs": ENVS, "stagger": False},
                            "ppo": {"num_steps": STEPS, "reward_scaling": scale, "gamma": 0.9,
                                    "normalize_obs": False},
                            "train": {"num_seeds": REPLICATES}})
    task = LinearBandit()
    policy = policies.GaussianPolicy(cfg, task)

    def proposal(params, obs):
        shape = obs.shape[:-1] + (D,)
        return jnp.broadcast_to(params["actor"]["mu"], shape), jnp.full(shape, SIGMA, jnp.float32)

    policy.proposal = proposal
    policy.value = lambda params, obs: jnp.zeros(obs.shape[:-1], jnp.float32)
    return variance.Measurement(cfg, PPO(cfg, task, policy), batches_per_call=BATCHES)


@functools.cache
def gradients(scale: float = 1.0) -> np.ndarray:
    m = measurement(scale)
    params = {"actor": {"mu": jnp.tile(jnp.asarray(MU)[None], (REPLICATES, 1))}, "critic": {}}
    stats = jax.vmap(lambda _: RunningStats.create(LinearBandit.obs_size))(jnp.arange(REPLICATES))
    out = m.gradients(params, stats, variance.batch_keys(m.cfg, BATCHES))
    return out["proposal"]


def test_closed_form_mean_and_covariance():
    """Pooled over 200 replicates (200 x 64 batches), the mean gradient is -w and every figure's
    95% interval holds its closed form (a 95% test at these fixed keys); the plain ratio
    tr Cov / |mean g|^2 of one replicate is biased low by about 1 / (1 + nvar / N), as documented."""
    g = gradients()[:200]
    np.testing.assert_allclose(g.reshape(-1, D).mean(0), -W, atol=0.02)
    st = variance.stats_from_gram(variance.gram(g), variance.bootstrap_indices(200, BATCHES, 300))
    for name, want in truth().items():
        lo, hi = st[f"{name}_ci"]
        assert lo <= want <= hi, (name, want, st[name], lo, hi)
        assert abs(st[name] / want - 1) < 0.05, (name, want, st[name])
    t = truth()
    plain = np.mean(st["per_seed"]["normalized_variance_plain"])
    expect = t["variance"] / (t["signal"] + t["variance"] / BATCHES)
    assert abs(plain / expect - 1) < 0.05, (plain, expect)


def test_cosine_is_the_mean_over_pairs():
    """The cosine figure equals the mean of cos(g_i, g_j) over pairs i != j, by a Python loop."""
    g = np.asarray(gradients()[:1, :12], np.float64)
    pairs = [g[0, i] @ g[0, j] / np.linalg.norm(g[0, i]) / np.linalg.norm(g[0, j])
             for i in range(12) for j in range(12) if i != j]
    st = variance.stats_from_gram(variance.gram(g), variance.bootstrap_indices(1, 12, 100))
    assert st["cosine"] == pytest.approx(np.mean(pairs), rel=1e-9)
    want_var = np.sum(np.var(g[0], axis=0, ddof=1))
    assert st["variance"] == pytest.approx(want_var, rel=1e-9)
    assert st["mean_sq_norm"] == pytest.approx(np.sum(g[0].mean(0) ** 2), rel=1e-9)


def test_reward_scale():
    """Rewards x c (ppo.reward_scaling), same keys: raw variance and |E g|^2 scale by c^2, the
    normalised variance and the cosine do not change."""
    c = 3.0
    idx = variance.bootstrap_indices(4, BATCHES, 100)
    a = variance.stats_from_gram(variance.gram(gradients()[:4]), idx)
    b = variance.stats_from_gram(variance.gram(gradients(c)[:4]), idx)
    assert b["variance"] == pytest.approx(c**2 * a["variance"], rel=1e-4)
    assert b["signal"] == pytest.approx(c**2 * a["signal"], rel=1e-4)
    assert b["normalized_variance"] == pytest.approx(a["normalized_variance"], rel=1e-4)
    assert b["cosine"] == pytest.approx(a["cosine"], rel=1e-4)
    np.testing.assert_allclose(b["normalized_variance_ci"], a["normalized_variance_ci"], rtol=1e-4)


def test_bootstrap_coverage():
    """Each of 400 independent replicates' 95% interval (64 batches) holds the closed form at about
    the nominal rate (percentile intervals of a variance undercover slightly at this size)."""
    g = gradients()
    t = truth()
    hits = {k: 0 for k in t}
    for s in range(REPLICATES):
        st = variance.stats_from_gram(variance.gram(g[s:s + 1]),
                                      variance.bootstrap_indices(1, BATCHES, 400, seed=s))
        for k, want in t.items():
            lo, hi = st[f"{k}_ci"]
            hits[k] += lo <= want <= hi
    rates = {k: v / REPLICATES for k, v in hits.items()}
    assert all(0.91 <= rate <= 0.98 for rate in rates.values()), rates


# -- input checks, before anything compiles -------------------------------------------------------


@pytest.fixture
def no_compile(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("compiled before the input was checked")

    monkeypatch.setattr(variance.Measurement, "__init__", refuse)
    monkeypatch.setattr(variance.command, "initial_source", refuse)
    monkeypatch.setattr(variance.command, "load_source", refuse)


def _fake_run(tmp_path: pathlib.Path, ckpt_task: str) -> pathlib.Path:
    run = tmp_path / "run"
    run.mkdir(parents=True)
    cfg = config.load("cartpole-swingup", preset="cpu")
    (run / "config.yaml").write_text(config.dump(cfg))
    checkpoint.save(run / "checkpoints", 20, {"x": np.zeros(3)}, {"task": ckpt_task, "num_seeds": 1})
    return run


def _error(capsys, argv) -> str:
    assert cli.main(["variance", "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "error:" in err, err
    return err


def test_bad_input(tmp_path, capsys, no_compile):
    err = _error(capsys, ["--task", "cartpole-swingup", "--preset", "cpu", "--batches", "4"])
    assert "--batches 4" in err and "8" in err
    run = _fake_run(tmp_path, "pendulum-swingup")
    err = _error(capsys, [str(run), "--depths", "0"])
    assert "of task 'pendulum-swingup'" in err
    err = _error(capsys, ["--task", "cartpole-swingup", "--preset", "cpu", "--depths", "0", "6",
                          "--set", "tree.branching=[8,8]"])
    assert "depth 6" in err and "memory" in err
    err = _error(capsys, ["--task", "cartpole-swingup", "--preset", "cpu", "--depths", "-1"])
    assert "depth must be >= 0" in err
    ok = _fake_run(tmp_path / "ok", "cartpole-swingup")
    err = _error(capsys, [str(ok), "--depths", "1", "--set", "task=pendulum-swingup"])
    assert "checkpoint is of task 'cartpole-swingup'" in err


def test_at_return_picks_first_checkpoint_per_seed(tmp_path):
    """Seed s's checkpoint is the first evaluated one whose return reached F x its final return."""
    run = tmp_path / "run"
    run.mkdir()
    cfg = config.load("cartpole-swingup", None, ["train.num_seeds=2"], "cpu")
    (run / "config.yaml").write_text(config.dump(cfg))
    rows = [(10, [10, 50]), (20, [40, 60]), (30, [80, 90]), (40, [100, 100])]
    with open(run / "metrics.jsonl", "w") as f:
        for it, per in rows:
            f.write(json.dumps({"kind": "eval", "mode": "mean", "iteration": it,
                                "per_seed_mean": per}) + "\n")
    for it, _ in rows:
        if it != 20:
            checkpoint.save(run / "checkpoints", it, {"x": np.zeros(1)},
                            {"task": cfg.task, "num_seeds": 2})
    picks = variance.at_return_checkpoints(run, cfg, 0.3)
    assert [p["iteration"] for p in picks] == [30, 10]  # seed 0: 40 >= 30 at 20 has no checkpoint
    assert [p["final_return"] for p in picks] == [100, 100]
    with pytest.raises(variance.VarianceError, match="fraction"):
        variance.at_return_checkpoints(run, cfg, 1.5)


# -- along training: the rows and the plot -----------------------------------------------------------


def test_variance_rows_logged_and_plotted(tmp_path):
    """``{"kind": "variance"}`` rows go to metrics.jsonl (no CSV beside it), and `stmax plot` draws
    their proposal figure beside the return."""
    from stmax_mjx import plot, runs, train

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(config.dump(config.load("cartpole-swingup", preset="cpu")))
    log = runs.MetricsLog(run)
    ys = [4.0, 2.0, 1.0]
    for i, y in enumerate(ys, start=1):
        log.write({"kind": "train", "iteration": i, "env_steps": 100 * i, "time": i, "loss": 0.5})
        log.write(train.eval_record(np.full((1, 2), 10.0 * i), "mean", i, 100 * i, float(i)))
        log.write({"kind": "variance", "iteration": i, "env_steps": 100 * i, "time": float(i),
                   "proposal/normalized_variance": y, "proposal/normalized_variance_ci": [y / 2, 2 * y]})
    assert [r["kind"] for r in runs.read_metrics(run)].count("variance") == 3
    assert not list(run.glob("*.csv"))
    curve = plot.variance_curve(run)
    np.testing.assert_array_equal(curve["y"], ys)
    np.testing.assert_array_equal(curve["high"], [2 * y for y in ys])
    out = plot.plot_runs([run], tmp_path / "c.png")
    import matplotlib.image

    assert matplotlib.image.imread(out).shape[1] > 1.5 * 120 * 7  # two panels: wider than one


def test_variance_every_is_checked():
    with pytest.raises(config.ConfigError, match="train.variance_every"):
        config.from_dict({"train": {"variance_every": 3, "iterations_per_call": 2}})
    with pytest.raises(config.ConfigError, match="train.variance_every"):
        config.from_dict({"train": {"variance_every": -1}})


def test_ratio_of_scaled_gradients():
    """Ratios between configurations: gradients x c give a variance ratio c^2 (its paired interval
    the single point) and a normalised-variance ratio 1; an unbounded denominator gives None."""
    K = variance.gram(gradients()[:3])
    idx = variance.bootstrap_indices(3, BATCHES, 200)
    r = variance.ratio(4.0 * K, K, idx)
    assert r["variance"] == pytest.approx(4.0) and r["normalized_variance"] == pytest.approx(1.0)
    np.testing.assert_allclose(r["variance_ci"], [4.0, 4.0], rtol=1e-9)
    zero = np.zeros_like(K)  # zero gradients: no signal, an unbounded normalised variance
    assert variance.ratio(K, zero, idx)["normalized_variance"] is None


def test_leaf_ratios_are_to_the_lowest_depth_with_a_leaf():
    """The leaf group exists from depth 1: its ratios are to the lowest depth measured with it
    (leaf gradients x 2 at depth 3 give a variance ratio 4 to depth 1, the bound's gamma^4), and
    the proposal's stay to depth 0."""
    K = variance.gram(gradients()[:3])

    def result(depth, c_leaf, c_prop):
        gram = {"proposal": (c_prop ** 2 * K).tolist()}
        if depth:
            gram["leaf"] = (c_leaf ** 2 * K).tolist()
        return {"depth": depth, "gram": gram}

    results = [result(0, 0, 1.0), result(1, 1.0, 1.0), result(3, 2.0, 3.0)]
    variance.add_ratios(results, 0.9, 200)
    d0, d1, d3 = results
    assert "ratio_to_base" not in d0 and "ratio_to_base" not in d1
    leaf = d3["ratio_to_base"]["leaf"]
    assert leaf["base_depth"] == 1 and leaf["gamma_2d"] == pytest.approx(0.9 ** 4)
    assert leaf["variance"] == pytest.approx(4.0) and leaf["normalized_variance"] == pytest.approx(1.0)
    assert d3["ratio_to_depth0"]["proposal"]["variance"] == pytest.approx(9.0)
    assert d3["gamma_2d"] == pytest.approx(0.9 ** 6)
    one = [result(2, 1.0, 1.0)]  # one depth: nothing to divide by
    variance.add_ratios(one, 0.9, 200)
    assert "ratio_to_base" not in one[0] and "ratio_to_depth0" not in one[0]
    # Held edges: a leaf at depth d is d * m control steps deep, and gamma is per control step.
    held = [result(1, 1.0, 1.0), result(3, 2.0, 3.0)]
    for r in held:
        r["tree"] = {"depth": r["depth"], "edge_steps": 4}
    variance.add_ratios(held, 0.9, 200)
    assert held[0]["gamma_2d"] == pytest.approx(0.9 ** 8)
    assert held[1]["gamma_2d"] == pytest.approx(0.9 ** 24)
    assert held[1]["ratio_to_base"]["leaf"]["gamma_2d"] == pytest.approx(0.9 ** 16)


def test_table_header_states_the_source_as_text():
    """The header's source is words, not a dict's repr."""
    from stmax_mjx.variance.command import format_source, format_table

    src = {"run_dir": "runs/x", "iterations": [40, 40]}
    assert format_source(src) == "run runs/x, checkpoint 40"
    assert format_source({"run_dir": "r", "at_return": 0.5, "iterations": [10, 20],
                          "returns": [1.25, 2.5], "final_returns": [3.0, 4.0]}) == (
        "run r, at return 0.5, checkpoint 10/20, return 1.25/2.5, final return 3/4")
    assert format_source({"initial": True}) == "initial parameters"
    doc = {"task": "cartpole-swingup", "seeds": 2, "batches": 8, "num_envs": 4, "num_steps": 3,
           "source": src, "configs": []}
    header = format_table(doc).splitlines()[0]
    assert header == ("cartpole-swingup: 2 seed(s) x 8 batches of 4 envs x 3 steps; source: run "
                      "runs/x, checkpoint 40; normaliser: the source's")
    assert "{" not in header
    doc["normaliser"] = {"statistics": "visited states", "steps": 11, "envs": 4}
    assert format_table(doc).splitlines()[0].endswith(
        "; normaliser: statistics of the visited states (11 steps x 4 envs per seed)")


class Counter(Bandit):
    """Observation ``[t, 3]`` at step t of an episode that never ends (within 1000 steps)."""

    episode_length = 1000

    def reset(self, key):
        return self._state(jnp.array([0.0, 3.0]), 0.0, 0, False, False)

    def step(self, state, action):
        t = state.step + 1
        return self._state(jnp.array([t, 3.0], jnp.float32), 0.0, t, False, False)


def test_visited_normaliser_is_the_statistics_of_the_visited_states():
    """`Measurement.visited_stats` over S steps from reset of E envs: the running statistics of
    the observations ``[t, 3]`` for t = 0..S, i.e. mean [S / 2, 3] and variance [((S + 1)^2 - 1)
    / 12, 0] (a discrete uniform), per seed; `normaliser_of` says which statistics a measurement
    uses: visited states at initial parameters, the checkpoint's at a run's."""
    from stmax_mjx.variance.command import normaliser_of

    steps, envs = 11, 4
    cfg = config.from_dict({"env": {"num_envs": envs, "stagger": False},
                            "ppo": {"num_steps": 3, "normalize_obs": True},
                            "train": {"num_seeds": 2}})
    task = Counter()
    m = variance.Measurement(cfg, PPO(cfg, task, policies.GaussianPolicy(cfg, task)))
    params = jax.vmap(lambda k: m.policy.init(k, k))(jax.random.split(jax.random.key(0), 2))
    stats = jax.vmap(lambda _: RunningStats.create(task.obs_size))(jnp.arange(2))
    got = m.visited_stats(params, stats, jax.random.split(jax.random.key(1), 2), steps)
    np.testing.assert_allclose(got.count, envs * (steps + 1), rtol=1e-5)
    np.testing.assert_allclose(got.mean, [[steps / 2, 3.0]] * 2, rtol=1e-4)
    np.testing.assert_allclose(got.var, [[((steps + 1) ** 2 - 1) / 12, 0.0]] * 2, rtol=1e-3, atol=1e-3)
    assert normaliser_of({"initial": True}, "auto", cfg, 8) == {
        "statistics": "visited states", "steps": 8 + 3, "envs": envs}
    assert normaliser_of({"run_dir": "r"}, "auto", cfg, 8)["statistics"].startswith("the checkpoint's")
    assert normaliser_of({"initial": True}, "source", cfg, 0) == {"statistics": "initial (reset states)"}
    with pytest.raises(variance.VarianceError, match="--normaliser"):
        normaliser_of({"initial": True}, "reset", cfg, 0)
