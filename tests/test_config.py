"""Configs: every file in configs/ loads and round-trips; bad input is a clear error naming the key."""

from __future__ import annotations

import dataclasses
import pathlib

import pytest
import yaml

import tasks
from stmax_mjx import config
from stmax_mjx.config import ConfigError

CONFIGS = sorted(p for p in config.CONFIG_DIR.glob("*.yaml"))


def test_one_config_per_task():
    assert {p.stem for p in CONFIGS} == set(tasks.names()) | {"defaults"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
@pytest.mark.parametrize("preset", ["none", "cpu", "gpu"])
def test_config_loads_and_round_trips(path: pathlib.Path, preset: str):
    task = None if path.stem == "defaults" else path.stem
    cfg = config.load(task, preset=preset)
    if task:
        assert cfg.task == task
    again = config.from_dict(yaml.safe_load(config.dump(cfg)))
    assert again == cfg
    # Every key written in the file is a real config key with the value the file gives.
    data = config.read_yaml(path)
    data.pop("presets", None)
    flat = config.to_dict(cfg)

    def check(node, ref, prefix=""):
        for k, v in node.items():
            if isinstance(v, dict):
                check(v, ref[k], f"{prefix}{k}.")
            elif preset == "none":
                assert ref[k] == v, f"{path.name}: {prefix}{k}"

    check(data, flat)


def test_cpu_preset_is_smaller():
    gpu, cpu = config.load("cartpole-balance", preset="gpu"), config.load("cartpole-balance", preset="cpu")
    assert cpu.env.num_envs < gpu.env.num_envs
    assert cpu.train.total_env_steps < gpu.train.total_env_steps


@pytest.mark.parametrize("overrides,match", [
    (["ppo.gama=0.9"], r"unknown config key ppo\.gama"),
    (["nonsense=1"], r"unknown config key nonsense"),
    (["ppo.num_steps=abc"], r"ppo\.num_steps: expected an integer"),
    (["ppo.num_steps=2.5"], r"ppo\.num_steps: expected an integer"),
    (["ppo.normalize_obs=3"], r"ppo\.normalize_obs: expected true/false"),
    (["network.activation=sigmoid"], r"network\.activation: 'sigmoid' is not one of"),
    (["ppo.num_minibatches=7"], r"ppo\.num_minibatches: 7 does not divide the batch"),
    (["ppo.gamma=1.5"], r"ppo\.gamma: must be in \[0, 1\]"),
    (["env.num_envs=0"], r"env\.num_envs: must be > 0"),
    (["ppo.learning_rate=-1"], r"ppo\.learning_rate: must be > 0"),
    (["network.policy_hidden=[]"], r"network\.policy_hidden: must be a non-empty list"),
    (["task=cartpole-flip"], r"unknown task 'cartpole-flip'; known tasks: acrobot-swingup"),
    (["ppo=3"], r"ppo: expected a mapping"),
    (["novalue"], r"expected key=value"),
    (["train.iterations_per_call=0"], r"train\.iterations_per_call: must be > 0"),
    (["train.iterations_per_call=4", "eval.every=50"],
     r"eval\.every: must be a multiple of train\.iterations_per_call = 4, got 50"),
    (["train.iterations_per_call=5", "eval.every=0", "train.checkpoint_every=12"],
     r"train\.checkpoint_every: must be a multiple of train\.iterations_per_call = 5, got 12"),
])
def test_bad_values_are_errors_naming_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match):
        config.load("cartpole-balance", overrides=overrides, preset="none")


def test_iterations_rounded_up_to_whole_calls():
    cfg = config.load("cartpole-balance", preset="none", overrides=[
        "env.num_envs=8", "ppo.num_steps=8", "train.total_env_steps=640",   # 10 iterations
        "train.iterations_per_call=4", "eval.every=4", "train.checkpoint_every=4"])
    assert cfg.num_iterations == 12


def test_set_overrides_and_lists():
    cfg = config.load("cartpole-swingup", overrides=["ppo.gamma=0.9", "network.policy_hidden=[8,4]",
                                                     "env.num_envs=128"], preset="gpu")
    assert cfg.ppo.gamma == 0.9 and cfg.network.policy_hidden == (8, 4) and cfg.env.num_envs == 128


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        config.load("cartpole-balance", config_file=tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("ppo: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        config.load("cartpole-balance", config_file=bad)
    bad.write_text("presets:\n  tpu: {}\n")
    with pytest.raises(ConfigError, match="presets"):
        config.load("cartpole-balance", config_file=bad)


def test_every_field_is_documented():
    docs = config.field_docs()
    flat_keys = []

    def walk(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                flat_keys.append(f"{prefix}{k}")

    walk(config.to_dict(config.Config()))
    missing = [k for k in flat_keys if k not in docs]
    assert not missing, f"undocumented config keys: {missing}"


def test_tree_config_checks():
    cfg = config.load("cartpole-swingup", overrides=["tree.depth=2", "tree.branching=[16,4]"], preset="gpu")
    assert cfg.tree.shape_branching() == (16, 4)
    assert config.load("cartpole-swingup", overrides=["tree.depth=3", "tree.branching=[8,2]"],
                       preset="none").tree.shape_branching() == (8, 2, 2)
    with pytest.raises(ConfigError, match=r"tree\.memory_budget_gb: the tree needs .* GiB .* lower"):
        config.load("walker-walk", overrides=["tree.depth=3", "tree.branching=[64,8,4]"], preset="gpu")
    with pytest.raises(ConfigError, match=r"tree\.branching: 3 widths for depth 2"):
        config.load("cartpole-swingup", overrides=["tree.depth=2", "tree.branching=[4,2,2]"], preset="none")
    with pytest.raises(ConfigError, match=r"tree\.max_width"):
        config.load("cartpole-swingup", overrides=["tree.depth=2", "tree.branching=[8,2]",
                                                   "tree.max_width=4"], preset="none")
    with pytest.raises(ConfigError, match=r"tree\.variant: 'F' is not one of"):
        config.load("cartpole-swingup", overrides=["tree.variant=F"], preset="none")
    for overrides, message in [
        (["tree.estimator=mc"], r"tree\.estimator: 'mc' is not one of \['snis', 'exact'\]"),
        (["tree.depth=1", "ppo.gamma=0"], r"ppo\.gamma: must be > 0 with a tree"),
        (["tree.depth=1", "tree.branching=[4,0]"], r"tree\.branching: 2 widths for depth 1"),
        (["tree.depth=2", "tree.branching=[4,0]"], r"tree\.branching: must be positive widths"),
        (["tree.depth=1", "tree.gaussian_sigma=0"], r"tree\.gaussian_sigma: must be > 0"),
        (["tree.depth=1", "tree.max_width=-1"], r"tree\.max_width: must be >= 0"),
    ]:
        with pytest.raises(ConfigError, match=message):
            config.load("cartpole-swingup", overrides=overrides, preset="none")


REMOVED = [("ppo", "lr_schedule", "linear"), ("tree", "mean_candidate", True),
           ("tree", "candidate_ent_coef", 0.3)]


@pytest.mark.parametrize("section,key,other", REMOVED, ids=lambda x: str(x))
def test_removed_keys_in_old_runs(tmp_path, section, key, other):
    """A run's config.yaml written before an option was removed loads where it holds the option's
    old default (the key is dropped), and is a one-line error naming the value it trained with
    otherwise; ``--set`` of the key is the ordinary unknown-key error."""
    from stmax_mjx import runs

    default = config.RUN_REMOVED[section][key][0]
    data = config.to_dict(config.load("cartpole-swingup", preset="cpu"))
    data[section][key] = default
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(data))
    assert runs.load_run_config(tmp_path) == config.load("cartpole-swingup", preset="cpu")
    data[section][key] = other
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as err:
        runs.load_run_config(tmp_path)
    assert "\n" not in str(err.value)
    assert f"{section}.{key}: this option was removed; the run trained with " \
           f"{section}.{key}={other!r}" in str(err.value)
    with pytest.raises(ConfigError, match=rf"unknown config key {section}\.{key}; known keys"):
        config.load("cartpole-swingup", overrides=[f"{section}.{key}={default}"], preset="none")
    with pytest.raises(ConfigError, match=rf"unknown config key {section}\.{key}"):
        config.from_dict(data)  # only a run's config.yaml gets the rule


def test_committed_run_configs_load():
    """Every run directory committed under benchmarks/results (written by the code of its day)
    loads with today's code."""
    from stmax_mjx import runs

    results = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "results"
    dirs = sorted(p.parent for p in results.rglob("config.yaml"))
    assert dirs
    for d in dirs:
        runs.load_run_config(d)


def test_yaml_syntax_error_is_one_line_with_line_and_column(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("ppo:\n  gamma: 0.9\n  lr: [1, 2\nenv: {}\n")
    with pytest.raises(ConfigError) as e:
        config.load("cartpole-balance", config_file=bad)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg == (f"{bad}: not valid YAML: line 4, column 4: expected ',' or ']', but got ':' "
                   "(while parsing a flow sequence at line 3, column 7)")
    run = tmp_path / "run"  # a run directory's config.yaml: the same one line
    run.mkdir()
    (run / "config.yaml").write_text("task: cartpole-balance\n tree: 1\n")
    from stmax_mjx import runs
    with pytest.raises(ConfigError) as e:
        runs.load_run_config(run)
    assert str(e.value) == (f"{run / 'config.yaml'}: not valid YAML: line 2, column 6: mapping "
                            "values are not allowed here")


def test_short_branching_is_padded_said_and_saved_padded():
    notes = []
    cfg = config.load("cartpole-swingup", overrides=["tree.depth=3", "tree.branching=[8]"],
                      preset="none", notes=notes)
    assert notes == ["tree.branching [8] padded to [8, 8, 8] for tree.depth=3"]
    assert cfg.tree.branching == (8, 8, 8) == cfg.tree.shape_branching()
    assert config.from_run_dict(yaml.safe_load(config.dump(cfg))).tree.branching == (8, 8, 8)
    short = dataclasses.replace(cfg, tree=dataclasses.replace(cfg.tree, branching=(8,)))  # an old run
    assert config.tree_memory_bytes(short) == config.tree_memory_bytes(cfg)
    notes.clear()
    full = config.load("cartpole-swingup", overrides=["tree.depth=2", "tree.branching=[8,2]"],
                       preset="none", notes=notes)
    assert notes == [] and full.tree.branching == (8, 2)
    assert config.load("cartpole-swingup", preset="none", notes=notes).tree.branching == (8,)  # depth 0
    assert notes == []


def test_rounded_budget_is_said():
    cfg = config.load("cartpole-swingup", preset="none", overrides=[
        "train.total_env_steps=1000", "env.num_envs=32", "ppo.num_steps=8"])
    assert config.rounding_note(cfg) == ("train.total_env_steps 1000 -> 1024: whole iterations of "
                                         "env.num_envs 32 x ppo.num_steps 8 = 256 env steps")
    cfg = config.load("cartpole-swingup", preset="none", overrides=[
        "train.total_env_steps=1000", "env.num_envs=32", "ppo.num_steps=8",
        "train.iterations_per_call=3", "eval.every=3", "train.checkpoint_every=3"])
    assert config.rounding_note(cfg) == (
        "train.total_env_steps 1000 -> 1536: whole iterations of env.num_envs 32 x ppo.num_steps 8 "
        "= 256 env steps x train.iterations_per_call 3 = 768")
    cfg = config.load("cartpole-swingup", preset="none", overrides=[
        "train.total_env_steps=1024", "env.num_envs=32", "ppo.num_steps=8"])
    assert config.rounding_note(cfg) is None
