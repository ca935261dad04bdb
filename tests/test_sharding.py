"""Training over several devices (`stmax_mjx.sharding`) against the same training on one device.

The runs happen in a child process with 4 simulated CPU devices (`tests/multidevice_runs.py`, the
``multidevice`` fixture of tests/conftest.py, shared with tests/test_distributed.py: the XLA flag
must be set before JAX creates its CPU client); this process reads their run directories.
The reference of every comparison is the one-device run, which compiles without any sharding. N
devices sum in another order, so results agree to float tolerance, not bit for bit: the training
metrics and the final checkpoints tightly; the evaluation returns (1000-step episodes, which
amplify last-bit differences of the parameters) within a few percent.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from stmax_mjx import checkpoint, cli, config, sharding, train
from tests.multidevice_runs import DEPTH0

TIMING = {"time", "sps"}
INTEGER = {"iteration", "env_steps", "train_episodes", "nonfinite_resets", "episodes"}


@pytest.fixture(scope="module")
def runs(multidevice):
    """tests/multidevice_runs.py's runs (the child process of tests/conftest.py's fixture)."""
    return multidevice


def _leaves(run_dir):
    cfg = train.load_run_config(run_dir)
    state, meta = checkpoint.load(checkpoint.find(run_dir / "checkpoints"), train.template(cfg))
    out = []
    for path, x in jax.tree_util.tree_flatten_with_path(state)[0]:
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        out.append((jax.tree_util.keystr(path), np.asarray(x)))
    return meta["iteration"], out


def assert_same_training(want_dir, got_dir, eval_rtol=0.05):
    """Every train record (metrics to 1e-4 relative, counts exactly), every eval record where
    ``got_dir`` evaluates (returns to ``eval_rtol``) and every array of the final checkpoints
    (floats to 1e-4, keys, integers and flags exactly)."""
    want, got = train.read_metrics(want_dir), train.read_metrics(got_dir)
    if not any(r["kind"] == "eval" for r in got):  # a run that does not evaluate
        want = [r for r in want if r["kind"] == "train"]
    key = [(r["kind"], r["iteration"], r.get("mode")) for r in want]
    assert [(r["kind"], r["iteration"], r.get("mode")) for r in got] == key
    for a, b in zip(want, got, strict=True):
        assert set(a) == set(b)
        for k in sorted(set(a) - TIMING - {"kind", "mode"}):
            msg = f"{got_dir.name}: {a['kind']} {a.get('mode') or ''} iteration {a['iteration']} {k}"
            if k in INTEGER or a[k] is None:
                assert b[k] == a[k], msg
            elif a["kind"] == "eval":
                np.testing.assert_allclose(b[k], a[k], rtol=eval_rtol, atol=1.0, err_msg=msg)
            else:
                np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-5, err_msg=msg)
    (it_a, la), (it_b, lb) = _leaves(want_dir), _leaves(got_dir)
    assert it_a == it_b
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, a), (_, b) in zip(la, lb, strict=True):
        msg = f"{got_dir.name}: final checkpoint {path}"
        assert a.shape == b.shape and a.dtype == b.dtype, msg
        if a.dtype.kind == "f":
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=2e-4, err_msg=msg)
        else:
            np.testing.assert_array_equal(b, a, err_msg=msg)


def _summary(report, name, devices, axis):
    s = report[name]["summary"]
    assert s["complete"] and (s["devices"], s["sharded_axis"]) == (devices, axis), s
    return s


@pytest.mark.parametrize("name, devices, axis", [("d0-n2", 2, "seeds"), ("d0-n4", 4, "envs")])
def test_depth0_devices_reproduce_one_device(runs, name, devices, axis):
    """Plain PPO, 2 seeds x 8 envs, 4 iterations: on 2 devices (a seed each) and on 4 (2 envs of
    each seed each, evaluated on the 4 devices too) as on one."""
    out, report = runs
    _summary(report, name, devices, axis)
    assert_same_training(out / "d0-n1", out / name)


def test_tree_devices_reproduce_one_device(runs):
    """SoftTreeMax at depth 1 (4 candidates), 1 seed x 8 envs: the envs and their trees split over 2
    devices, the rollout gathered for the global minibatches."""
    out, report = runs
    _summary(report, "d1-n2", 2, "envs")
    assert_same_training(out / "d1-n1", out / "d1-n2")


@pytest.mark.parametrize("name, resumed_on, axis", [("d0-n2-resume-n1", 1, None),
                                                     ("d0-n1-resume-n4", 4, "envs")])
def test_resume_on_another_device_count(runs, name, resumed_on, axis):
    """2 iterations on one device count, checkpointed, resumed on another (2 -> 1 and 1 -> 4):
    the uninterrupted one-device run."""
    out, report = runs
    _summary(report, name, resumed_on, axis)
    assert [r["iteration"] for r in train.read_metrics(out / name) if r["kind"] == "train"] == [1, 2, 3, 4]
    assert train.load_run_config(out / name).train.devices == (2 if resumed_on == 1 else 1)
    assert_same_training(out / "d0-n1", out / name)


def test_device_errors_before_anything_is_written(runs):
    """Envs that divide by neither the device count nor the seeds, and more devices than visible:
    one-line errors naming the numbers, raised before the run directory exists."""
    _, report = runs
    bad = report["d0-envs6-n4"]
    assert bad["error"] and not bad["wrote"]
    assert "env.num_envs=6" in bad["error"] and "train.devices=4" in bad["error"]
    assert "train.num_seeds=1" in bad["error"]
    many = report["d0-n8"]
    assert "train.devices=8" in many["error"] and "only 4 cpu device" in many["error"]
    assert not many["wrote"]


def _cfg(*extra):
    return config.load("cartpole-balance", overrides=[*DEPTH0, *extra], preset="none")


def test_this_process_sees_one_device():
    """The one-device tests below need it (the runs have their own process)."""
    assert jax.device_count() == 1


def test_resolve_counts():
    """Devices from the config: 0 is every visible device; the split axis is the seeds where they
    divide, else the envs."""
    assert sharding.resolve(_cfg(), visible=4) == 4
    assert sharding.resolve(_cfg("train.devices=2"), visible=4) == 2
    assert sharding.axis_of(_cfg(), 2) == "seeds" and sharding.axis_of(_cfg(), 4) == "envs"
    with pytest.raises(sharding.DeviceError, match=r"env.num_envs=6 is not divisible by the 4 "
                                                    r"visible devices .*train.num_seeds=1"):
        sharding.resolve(_cfg("env.num_envs=6", "train.num_seeds=1"), visible=4)
    with pytest.raises(config.ConfigError, match="train.devices: must be >= 0, got -1"):
        _cfg("train.devices=-1")


def test_one_device_compiles_without_sharding():
    """On one device the trainer sets no sharding anywhere (the functions of a run before
    `--devices` existed)."""
    t = train.Trainer(_cfg())
    assert t.devices == 1 and t.state_shardings is None and t.ppo.shard_envs is None


def test_cli_devices_error(tmp_path, capsys):
    """`stmax train --devices 2` on a host with one device: a one-line error, exit code 2, no
    run directory."""
    out = tmp_path / "run"
    code = cli.main(["train", "cartpole-balance", "--devices", "2", "--out", str(out),
                     "--preset", "none", "--no-progress", "--set", *DEPTH0])
    err = capsys.readouterr().err.strip()
    assert code == 2 and not out.exists()
    assert err.count("\n") == 0 and "train.devices=2" in err and "only 1 cpu device" in err, err
