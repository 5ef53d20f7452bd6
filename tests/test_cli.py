"""Tests of vhr_jax.cli: JSON round trip, config hash, dotted overrides, errors, --help, run_cli."""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Literal

import pytest

from vhr_jax import cli
from vhr_jax.cli import ConfigError

REPO_ROOT = Path(__file__).resolve().parents[1]


class Task(enum.IntEnum):
    DRESSING = 0
    BATHING = 1
    DISH_WASHING = 2


class Target(enum.Enum):
    FORCE = "force"
    CONTACT = "contact"


@dataclasses.dataclass(frozen=True)
class MlpConfig:
    """Per-point MLP.

    Attributes:
      hidden_widths: widths of the hidden layers,
        input side first.
      activation: the nonlinearity.
    """

    hidden_widths: tuple[int, ...] = (64, 64)
    activation: Literal["relu", "gelu"] = "relu"


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Model settings.

    Attributes:
      target: what the head predicts.
      latent_size: width of the latent features.
      mlp: the per-point MLP.
    """

    target: Target = Target.FORCE
    latent_size: int = 32
    mlp: MlpConfig = dataclasses.field(default_factory=MlpConfig)

    def __post_init__(self):
        if self.latent_size < 1:
            raise ValueError(f"latent_size must be >= 1, got {self.latent_size}")


@dataclasses.dataclass(frozen=True)
class SenseConfig:
    """Observation settings.

    Attributes:
      voxel_size_m: voxel filter size [m].
      voxel_origin: None for a cloud-relative grid, else a fixed world corner [m].
      capacity: points of the observation.
    """

    voxel_size_m: float = 0.0156
    voxel_origin: tuple[float, float, float] | None = None
    capacity: int = 256

    def __post_init__(self):
        if not self.voxel_size_m > 0:
            raise ValueError(f"voxel_size_m must be > 0 m, got {self.voxel_size_m}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings.

    Attributes:
      lr: peak learning rate.
      steps, warmup_steps: optimiser steps in all and of the linear warm-up.
      progress: print a progress bar.
      name: run label.
      seed: None for seed 0, else the data seed.
    """

    lr: float = 1e-3
    steps: int = 100
    warmup_steps: int = 10
    progress: bool = True
    name: str = "run"
    seed: int | None = None

    def __post_init__(self):
        errors = []
        if not self.lr > 0:
            errors.append(f"lr must be > 0, got {self.lr}")
        if not 0 <= self.warmup_steps <= self.steps:
            errors.append(f"need 0 <= warmup_steps <= steps, got {self.warmup_steps}, {self.steps}")
        if errors:
            raise ValueError("invalid TrainConfig: " + "; ".join(errors))


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Solver settings.

    Attributes:
      substeps: substeps per frame.
    """

    substeps: int = 10

    def __post_init__(self):
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")


@dataclasses.dataclass(frozen=True)
class Config:
    """The example experiment.

    Attributes:
      task: which task's scenes.
      train: optimisation.
      model: the network.
      sense: the observation.
      solver: None for the task's own solver, else this one.
      unroll: loop unroll: a count, or true for a full unroll.
      ranges: (low, high) scale ranges.
    """

    task: Task = Task.DRESSING
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    sense: SenseConfig = dataclasses.field(default_factory=SenseConfig)
    solver: SolverConfig | None = None
    unroll: int | bool = 1
    ranges: tuple[tuple[float, float], ...] = ((0.8, 1.2),)

    def __post_init__(self):
        if self.sense.capacity < self.model.latent_size:
            raise ValueError(f"sense.capacity ({self.sense.capacity}) must be >= model.latent_size "
                             f"({self.model.latent_size})")


@dataclasses.dataclass(frozen=True)
class Pinhole:
    """A class without defaults.

    Attributes:
      fx, fy: focal lengths [px]. width: image width [px].
    """

    fx: float
    fy: float
    width: int


LEAF_PATHS = [
    "task", "train.lr", "train.steps", "train.warmup_steps", "train.progress", "train.name",
    "train.seed", "model.target", "model.latent_size", "model.mlp.hidden_widths",
    "model.mlp.activation", "sense.voxel_size_m", "sense.voxel_origin", "sense.capacity",
    "solver", "solver.substeps", "unroll", "ranges",
]


def _custom() -> Config:
    """A config with every field away from its default."""
    return Config(
        task=Task.BATHING,
        train=TrainConfig(lr=3e-4, steps=50, warmup_steps=5, progress=False, name="x", seed=7),
        model=ModelConfig(target=Target.CONTACT, latent_size=16,
                          mlp=MlpConfig(hidden_widths=(8, 4), activation="gelu")),
        sense=SenseConfig(voxel_size_m=0.02, voxel_origin=(0.0, -1.0, 0.5), capacity=128),
        solver=SolverConfig(substeps=3),
        unroll=True,
        ranges=((0.5, 0.6), (1.1, 1.3)),
    )


# ---- to_dict / from_dict ---------------------------------------------------------------------


@pytest.mark.parametrize("config", [Config(), _custom()], ids=["default", "custom"])
def test_round_trip_through_json(config):
    text = json.dumps(cli.to_dict(config))
    back = cli.from_dict(Config, json.loads(text))
    assert back == config
    assert type(back.sense.voxel_origin) is type(config.sense.voxel_origin)
    assert isinstance(back.ranges, tuple) and all(isinstance(r, tuple) for r in back.ranges)


def test_to_dict_serialisation_rules():
    data = cli.to_dict(_custom())
    assert data["task"] == "bathing"  # IntEnum: name lower-cased
    assert data["model"]["target"] == "contact"  # str-valued Enum: its value
    assert data["model"]["mlp"]["hidden_widths"] == [8, 4]  # tuples as lists
    assert data["ranges"] == [[0.5, 0.6], [1.1, 1.3]]
    assert data["unroll"] is True
    assert data["solver"] == {"substeps": 3}
    assert cli.to_dict(Config())["solver"] is None
    assert list(data) == ["task", "train", "model", "sense", "solver", "unroll", "ranges"]


def test_to_dict_makes_float_fields_floats():
    assert cli.to_dict(TrainConfig(lr=1))["lr"] == 1.0
    assert isinstance(cli.to_dict(TrainConfig(lr=1))["lr"], float)
    assert cli.config_hash(TrainConfig(lr=1)) == cli.config_hash(TrainConfig(lr=1.0))


def test_to_dict_rejects_unserialisable_values_naming_the_field():
    with pytest.raises(TypeError, match="train.name"):
        cli.to_dict(Config(train=TrainConfig(name=object())))


def test_from_dict_missing_keys_take_defaults():
    assert cli.from_dict(Config, {}) == Config()
    assert cli.from_dict(Config, {"train": {"lr": 0.5}}) == Config(train=TrainConfig(lr=0.5))


def test_from_dict_accepts_enum_names_and_values():
    assert cli.from_dict(Config, {"task": "DISH_WASHING"}).task is Task.DISH_WASHING
    assert cli.from_dict(Config, {"task": 1}).task is Task.BATHING
    assert cli.from_dict(Config, {"model": {"target": "FORCE"}}).model.target is Target.FORCE


def test_from_dict_unknown_key_suggests_the_right_one():
    with pytest.raises(ConfigError) as info:
        cli.from_dict(Config, {"train": {"lrr": 0.1}, "modle": {}})
    assert len(info.value.errors) == 2
    assert "train.lrr" in str(info.value) and "did you mean lr?" in str(info.value)
    assert "modle" in str(info.value) and "did you mean model?" in str(info.value)


def test_from_dict_collects_type_errors_and_validation():
    data = {"train": {"steps": 1.5, "progress": "yes"}, "sense": {"voxel_size_m": -1.0}, "task": "swim"}
    with pytest.raises(ConfigError) as info:
        cli.from_dict(Config, data)
    text = str(info.value)
    assert len(info.value.errors) == 4, text
    for needle in ("train.steps", "train.progress", "voxel_size_m must be > 0", "task"):
        assert needle in text


def test_from_dict_required_fields():
    assert cli.from_dict(Pinhole, {"fx": 1, "fy": 2.0, "width": 3}) == Pinhole(1.0, 2.0, 3)
    with pytest.raises(ConfigError, match="width: missing"):
        cli.from_dict(Pinhole, {"fx": 1.0, "fy": 1.0})


def test_from_dict_bool_is_not_an_int():
    with pytest.raises(ConfigError, match="train.steps"):
        cli.from_dict(Config, {"train": {"steps": True}})


# ---- config_hash -----------------------------------------------------------------------------


def test_hash_equal_configs_hash_equal():
    h = cli.config_hash(Config())
    assert len(h) == cli.HASH_LENGTH and int(h, 16) >= 0
    assert cli.config_hash(Config()) == h
    assert cli.config_hash(cli.from_dict(Config, cli.to_dict(_custom()))) == cli.config_hash(_custom())


#: One override per leaf, each a value different from the default.
CHANGES = {
    "task": "bathing", "train.lr": "0.002", "train.steps": "101", "train.warmup_steps": "11",
    "train.progress": "false", "train.name": "other", "train.seed": "0", "model.target": "contact",
    "model.latent_size": "33", "model.mlp.hidden_widths": "64,65", "model.mlp.activation": "gelu",
    "sense.voxel_size_m": "0.0157", "sense.voxel_origin": "0,0,0", "sense.capacity": "257",
    "solver": '{"substeps": 10}', "solver.substeps": "11", "unroll": "2", "ranges": "[[0.8, 1.3]]",
}


def test_hash_changes_with_every_single_field():
    assert sorted(CHANGES) == sorted(LEAF_PATHS)
    base = Config()
    hashes = {"<default>": cli.config_hash(base)}
    for path, value in CHANGES.items():
        changed = cli.apply_overrides(base, [f"{path}={value}"])
        assert changed != base, path
        hashes[path] = cli.config_hash(changed)
    assert len(set(hashes.values())) == len(hashes), hashes


def test_hash_does_not_depend_on_dict_order():
    data = cli.to_dict(_custom())

    def reverse(d):
        return {k: reverse(v) if isinstance(v, dict) else v for k, v in reversed(list(d.items()))}

    shuffled = reverse(data)
    assert list(shuffled) != list(data)
    assert cli.config_hash(cli.from_dict(Config, shuffled)) == cli.config_hash(_custom())


def test_hash_is_the_same_in_another_process():
    script = textwrap.dedent("""
        import sys
        sys.path.insert(0, sys.argv[1])
        import test_cli
        from vhr_jax import cli
        print(cli.config_hash(test_cli._custom()))
    """)
    env = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": str(REPO_ROOT)}
    out = subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent)], env=env,
                         capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == cli.config_hash(_custom())


# ---- apply_overrides -------------------------------------------------------------------------


@pytest.mark.parametrize("override, path, expected", [
    ("train.lr=3e-4", "train.lr", 3e-4),
    ("train.lr=2", "train.lr", 2.0),
    ("train.steps=70", "train.steps", 70),
    ("train.progress=false", "train.progress", False),
    ("train.progress=No", "train.progress", False),
    ("train.progress=0", "train.progress", False),
    ("train.progress=TRUE", "train.progress", True),
    ("train.progress=yes", "train.progress", True),
    ("train.progress=1", "train.progress", True),
    ("train.name=hello world", "train.name", "hello world"),
    ("train.name=a=b", "train.name", "a=b"),
    ("train.seed=3", "train.seed", 3),
    ("train.seed=none", "train.seed", None),
    ("train.seed=NULL", "train.seed", None),
    ("task=bathing", "task", Task.BATHING),
    ("task=Dish_Washing", "task", Task.DISH_WASHING),
    ("task=2", "task", Task.DISH_WASHING),
    ("model.target=contact", "model.target", Target.CONTACT),
    ("model.target=FORCE", "model.target", Target.FORCE),
    ("model.mlp.activation=GELU", "model.mlp.activation", "gelu"),
    ("model.mlp.hidden_widths=64,32", "model.mlp.hidden_widths", (64, 32)),
    ("model.mlp.hidden_widths=16", "model.mlp.hidden_widths", (16,)),
    ("model.mlp.hidden_widths=", "model.mlp.hidden_widths", ()),
    ("model.mlp.hidden_widths=[1, 2]", "model.mlp.hidden_widths", (1, 2)),
    ("sense.voxel_origin=0,-1,2.5", "sense.voxel_origin", (0.0, -1.0, 2.5)),
    ("sense.voxel_origin=none", "sense.voxel_origin", None),
    ("ranges=[[0.1, 0.2], [0.3, 0.4]]", "ranges", ((0.1, 0.2), (0.3, 0.4))),
    ("ranges=((0.1, 0.2),)", "ranges", ((0.1, 0.2),)),
    ("unroll=4", "unroll", 4),
    ("unroll=true", "unroll", True),
    ("solver.substeps=5", "solver", SolverConfig(substeps=5)),  # built from defaults
    ('solver={"substeps": 4}', "solver", SolverConfig(substeps=4)),
    ("solver={}", "solver", SolverConfig()),
])
def test_override_parses_by_type(override, path, expected):
    config = cli.apply_overrides(Config(), [override])
    value = config
    for segment in path.split("."):
        value = getattr(value, segment)
    assert value == expected and type(value) is type(expected)


def test_override_sets_an_optional_section_to_none():
    assert cli.apply_overrides(_custom(), ["solver=none"]).solver is None


def test_override_keeps_everything_else_and_the_input():
    base = _custom()
    changed = cli.apply_overrides(base, ["model.mlp.hidden_widths=3"])
    assert base.model.mlp.hidden_widths == (8, 4)
    assert changed == dataclasses.replace(
        base, model=dataclasses.replace(base.model, mlp=dataclasses.replace(base.model.mlp, hidden_widths=(3,))))
    assert cli.apply_overrides(base, []) is base


def test_later_override_wins():
    assert cli.apply_overrides(Config(), ["train.steps=5", "train.warmup_steps=1", "train.steps=6"]).train.steps == 6


def test_cross_field_checks_see_all_overrides_together():
    # Alone, each of these violates warmup_steps <= steps; together they are valid.
    config = cli.apply_overrides(Config(), ["train.warmup_steps=500", "train.steps=1000"])
    assert (config.train.steps, config.train.warmup_steps) == (1000, 500)


@pytest.mark.parametrize("override, needle", [
    ("train.steps=1.5", "expected int"),
    ("train.steps=1e3", "expected int"),
    ("train.lr=fast", "expected float"),
    ("train.progress=maybe", "expected bool"),
    ("train.seed=x", "expected int | None"),
    ("task=swimming", "expected one of dressing, bathing, dish_washing"),
    ("model.target=torque", "expected one of force, contact"),
    ("model.mlp.activation=tanh", "expected one of relu, gelu"),
    ("model.mlp.hidden_widths=1,a", "expected int"),
    ("sense.voxel_origin=1,2", "expected 3 comma-separated values"),
    ("ranges=0.1,0.2", "as a literal"),
    ("ranges=[[0.1]]", "expected 2 values"),
    ("unroll=maybe", "expected int | bool"),
    ("solver=[1]", "expected a SolverConfig object"),
    ("train.steps", "expected key=value"),
    ("=3", "expected key=value"),
    ("train.lr.x=1", "train.lr is a float, not a config section"),
])
def test_bad_override_names_the_flag_and_the_type(override, needle):
    with pytest.raises(ConfigError) as info:
        cli.apply_overrides(Config(), [override])
    assert len(info.value.errors) == 1, info.value.errors
    message = info.value.errors[0]
    assert needle in message
    assert override.partition("=")[0] in message


def test_errors_are_collected_into_one_config_error():
    overrides = ["train.lr=abc", "model.latent_size=1.5", "sense.voxel_size_m=-0.1", "train.steps=30"]
    with pytest.raises(ConfigError) as info:
        cli.apply_overrides(Config(), overrides)
    errors = info.value.errors
    assert isinstance(info.value, ValueError)
    assert len(errors) == 3, errors
    assert errors[0].startswith("train.lr") and "expected float" in errors[0]
    assert errors[1].startswith("model.latent_size") and "expected int" in errors[1]
    assert errors[2].startswith("sense.voxel_size_m") and "voxel_size_m must be > 0" in errors[2]
    assert str(info.value) == "\n".join(errors)


def test_post_init_errors_at_several_levels_are_all_reported():
    overrides = ["train.warmup_steps=1000", "solver.substeps=0", "model.latent_size=0",
                 "sense.capacity=2"]
    with pytest.raises(ConfigError) as info:
        cli.apply_overrides(Config(), overrides)
    errors = info.value.errors
    assert len(errors) == 4, errors
    assert any(e.startswith("train.warmup_steps:") and "warmup_steps <= steps" in e for e in errors)
    assert any(e.startswith("solver.substeps:") and "substeps must be >= 1" in e for e in errors)
    assert any(e.startswith("model.latent_size:") and "latent_size must be >= 1" in e for e in errors)
    # The top level is still checked, with the failed model section unchanged.
    assert any(e.startswith("sense.capacity:") and "must be >= model.latent_size (32)" in e for e in errors)


def test_cross_level_post_init_error_names_the_flags():
    with pytest.raises(ConfigError) as info:
        cli.apply_overrides(Config(), ["sense.capacity=8", "train.steps=200"])
    (message,) = info.value.errors
    assert "sense.capacity" in message and "must be >= model.latent_size" in message


@pytest.mark.parametrize("typo, suggestion", [
    ("traing.lr", "train.lr"),
    ("train.lrr", "train.lr"),
    ("model.mlp.hiden_widths", "model.mlp.hidden_widths"),
    ("tsak", "task"),
])
def test_typo_suggests_the_right_path(typo, suggestion):
    with pytest.raises(ConfigError) as info:
        cli.apply_overrides(Config(), [f"{typo}=1"])
    (message,) = info.value.errors
    assert message.startswith(typo) and f"did you mean {suggestion}" in message


def test_unknown_path_without_a_close_match_lists_the_keys():
    with pytest.raises(ConfigError, match="train has lr, steps, warmup_steps"):
        cli.apply_overrides(Config(), ["train.zzzzzzzz=1"])


def test_config_error_from_a_string_and_pickle():
    import pickle

    error = ConfigError("one problem")
    assert error.errors == ["one problem"] and str(error) == "one problem"
    again = pickle.loads(pickle.dumps(ConfigError(["a", "b"])))
    assert again.errors == ["a", "b"]


# ---- describe / --help -----------------------------------------------------------------------


def test_describe_lists_every_leaf_with_type_and_doc():
    rows = cli.describe(Config)
    assert [path for path, _, _ in rows] == LEAF_PATHS
    table = {path: (tname, doc) for path, tname, doc in rows}
    assert table["train.lr"] == ("float", "peak learning rate.")
    assert table["model.mlp.hidden_widths"] == ("tuple[int, ...]", "widths of the hidden layers, input side first.")
    assert table["sense.voxel_origin"][0] == "tuple[float, float, float] | None"
    assert table["task"][0] == "{dressing,bathing,dish_washing}"
    assert table["model.target"][0] == "{force,contact}"
    assert table["model.mlp.activation"][0] == "{relu,gelu}"
    assert table["solver"] == ("SolverConfig | None", "None for the task's own solver, else this one.")
    assert table["unroll"][0] == "int | bool"
    # "a, b: doc" documents both fields
    assert table["train.steps"][1] == table["train.warmup_steps"][1] == "optimiser steps in all and of the linear warm-up."
    assert all(doc for _, _, doc in rows)


def test_describe_splits_several_entries_on_one_line():
    table = {path: doc for path, _, doc in cli.describe(Pinhole)}
    assert table == {"fx": "focal lengths [px].", "fy": "focal lengths [px].", "width": "image width [px]."}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="train", description="Train the example model.")
    parser.add_argument("--workdir", default="runs/example")
    cli.add_override_argument(parser, Config)
    return parser


def _squash(text: str) -> str:
    return " ".join(text.split())


def test_help_lists_every_field_with_type_default_and_doc(capsys):
    assert cli.run_cli(lambda args: 0, _parser(), ["--help"]) == 0
    out = capsys.readouterr().out
    assert "key=value" in out
    for path, tname, doc in cli.describe(Config):
        assert f"  {path}: {tname}" in out, path
        assert _squash(doc) in _squash(out), path
    assert "train.lr: float = 0.001" in out
    assert "model.mlp.hidden_widths: tuple[int, ...] = 64,64" in out
    assert "sense.voxel_origin: tuple[float, float, float] | None = none" in out
    assert "train.progress: bool = true" in out
    assert "task: {dressing,bathing,dish_washing} = dressing" in out


def test_help_without_defaults_for_a_class_that_needs_arguments(capsys):
    parser = argparse.ArgumentParser(prog="p")
    cli.add_override_argument(parser, Pinhole)
    assert cli.run_cli(lambda args: 0, parser, ["-h"]) == 0
    out = capsys.readouterr().out
    assert "  fx: float\n" in out and "image width [px]." in out


# ---- run_cli ---------------------------------------------------------------------------------


def _main(args: argparse.Namespace) -> int:
    config = cli.apply_overrides(Config(), args.overrides)
    print(cli.config_hash(config))
    return 0


def test_run_cli_success_returns_main_status(capsys):
    assert cli.run_cli(_main, _parser(), ["train.lr=0.01"]) == 0
    expected = cli.config_hash(cli.apply_overrides(Config(), ["train.lr=0.01"]))
    assert capsys.readouterr().out.strip() == expected
    assert cli.run_cli(lambda args: None, _parser(), []) == 0
    assert cli.run_cli(lambda args: 3, _parser(), []) == 3


def test_run_cli_bad_overrides_exit_2_without_traceback(capsys):
    rc = cli.run_cli(_main, _parser(), ["traing.lr=1", "train.steps=1.5", "sense.voxel_size_m=0"])
    captured = capsys.readouterr()
    assert rc == 2
    assert "Traceback" not in captured.err and captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 3 and all(line.startswith("error: ") for line in lines)
    assert "traing.lr" in lines[0] and "did you mean train.lr" in lines[0]
    assert "train.steps" in lines[1]
    assert "sense.voxel_size_m" in lines[2]


def test_run_cli_argparse_error_returns_2(capsys):
    assert cli.run_cli(_main, _parser(), ["--no-such-flag"]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_run_cli_user_errors(capsys):
    class DatasetError(Exception):
        pass

    def main(args):
        raise DatasetError("no shards in /data\nrun generate first")

    assert cli.run_cli(main, _parser(), [], user_errors=(DatasetError,)) == 2
    assert capsys.readouterr().err == "error: no shards in /data\n  run generate first\n"
    with pytest.raises(DatasetError):  # not listed: a bug, with its traceback
        cli.run_cli(main, _parser(), [])


def test_run_cli_keyboard_interrupt_returns_130():
    def main(args):
        raise KeyboardInterrupt

    assert cli.run_cli(main, _parser(), []) == 130


SCRIPT = '''
import argparse, dataclasses, sys
from vhr_jax import cli


@dataclasses.dataclass(frozen=True)
class Train:
    """Train.

    Attributes:
      lr: learning rate [1/step].
      steps: optimiser steps.
    """

    lr: float = 1e-3
    steps: int = 10

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")


@dataclasses.dataclass(frozen=True)
class Config:
    """Config.

    Attributes:
      train: optimisation.
    """

    train: Train = dataclasses.field(default_factory=Train)


def main(args):
    config = cli.apply_overrides(Config(), args.overrides)
    print(cli.to_dict(config))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="tiny")
    cli.add_override_argument(parser, Config)
    sys.exit(cli.run_cli(main, parser))
'''


@pytest.fixture(scope="module")
def tiny_script(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "tiny.py"
    path.write_text(SCRIPT)
    return path


def _run(script: Path, *argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    return subprocess.run([sys.executable, str(script), *argv], env=env, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("argv, flag", [
    (["train.lr=abc"], "train.lr"),
    (["traing.lr=1"], "traing.lr"),
    (["train.steps=0"], "train.steps"),
    (["train.steps=2.5", "train.lr=x"], "train.steps"),
    (["train.steps"], "train.steps"),
    (["--bogus"], "--bogus"),
])
def test_subprocess_bad_argv_exits_2_without_traceback(tiny_script, argv, flag):
    result = _run(tiny_script, *argv)
    assert result.returncode == 2, result
    assert "Traceback" not in result.stderr
    assert flag in result.stderr
    assert result.stdout == ""


def test_subprocess_suggestion_and_success(tiny_script):
    result = _run(tiny_script, "traing.lr=1")
    assert result.stderr.strip() == "error: traing.lr: unknown config option; did you mean train.lr?"
    result = _run(tiny_script, "train.lr=0.5", "train.steps=3")
    assert result.returncode == 0 and result.stdout.strip() == "{'train': {'lr': 0.5, 'steps': 3}}"


def test_subprocess_help(tiny_script):
    result = _run(tiny_script, "--help")
    assert result.returncode == 0
    assert "train.lr: float = 0.001" in result.stdout and "learning rate [1/step]." in result.stdout
    assert "train.steps: int = 10" in result.stdout and "optimiser steps." in result.stdout
