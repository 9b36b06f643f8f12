"""Configs: loading files by path with an argument, typed overrides, locking, JSON round trip, diffs."""

import json

import pytest
from ml_collections import ConfigDict

from scemos_jax.config import (
    ConfigError,
    apply_overrides,
    base_config,
    config_diff,
    config_from_json,
    config_to_json,
    load_config,
    load_config_json,
    split_config_spec,
)

EXPERIMENT = '''"""A test experiment: `scemos train tokenizer --config exp.py:tiny`."""
from ml_collections import ConfigDict

from scemos_jax.config import base_config


def get_config(arg=None):
    c = base_config()
    c.model = ConfigDict({"width": 512, "dims": (64, 128), "dropout": 0.1, "use_scene": True, "name": "ours",
                          "codebook": None})
    c.train.lr = 2e-4
    if arg == "tiny":
        c.model.width = 32
        c.train.steps = 20
    return c
'''


@pytest.fixture
def exp(tmp_path):
    path = tmp_path / "experiments" / "tokenizer" / "ours.py"
    path.parent.mkdir(parents=True)
    path.write_text(EXPERIMENT)
    return path


def test_load_with_argument_and_overrides(exp):
    full = load_config(exp)
    assert full.model.width == 512 and full.train.steps == 1000
    tiny = load_config(f"{exp}:tiny", ["train.steps=10", "--config.model.width=64", "model.dims=(8, 16, 32)",
                                       "model.dropout=0", "model.use_scene=false", "model.name=plain",
                                       "train.lr=1e-3", "model.codebook=[1, 2]"])  # fmt: skip
    assert tiny.train.steps == 10 and isinstance(tiny.train.steps, int)
    assert tiny.model.width == 64
    assert tiny.model.dims == (8, 16, 32)
    assert tiny.model.dropout == 0.0 and isinstance(tiny.model.dropout, float)  # an int is fine for a float field
    assert tiny.model.use_scene is False and tiny.model.name == "plain" and tiny.train.lr == 1e-3
    assert tiny.model.codebook == [1, 2]  # a None field takes any literal
    assert tiny.data.stride == 20  # base_config's fields are there
    # locked: a typo cannot add a field
    assert tiny.is_locked
    with pytest.raises(AttributeError):
        tiny.train.stpes = 3
    assert split_config_spec(f"{exp}:tiny") == (exp, "tiny") and split_config_spec(str(exp)) == (exp, None)


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.stpes=3", "train.stpes: unknown key"),
        ("modle.width=3", "has no group 'modle'"),
        ("train.steps=3.5", r"train.steps='3.5': expected an integer"),
        ("train.steps=true", "train.steps='true': expected an integer"),
        ("model.use_scene=maybe", "model.use_scene='maybe': expected a boolean"),
        ("model.dropout=high", "model.dropout='high': expected a number"),
        ("model.dims=64", r"model.dims='64': the field is tuple"),
        ("model.dims=(1, 'a')", r"model.dims\[1\]"),
        ("model=3", "model: is a group"),
        ("train.steps", "expected key=value"),
    ],
)
def test_bad_overrides_name_the_key(exp, override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(f"{exp}:tiny", [override])


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "missing.py")
    (tmp_path / "noget.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match="defines no get_config"):
        load_config(tmp_path / "noget.py")
    (tmp_path / "dict.py").write_text("def get_config(arg=None):\n    return {'a': 1}\n")
    with pytest.raises(ConfigError, match="expected an ml_collections ConfigDict"):
        load_config(tmp_path / "dict.py")
    (tmp_path / "noarg.py").write_text(
        "from ml_collections import ConfigDict\ndef get_config():\n    return ConfigDict({'a': 1})\n"
    )
    assert load_config(tmp_path / "noarg.py").a == 1
    with pytest.raises(ConfigError, match="takes no argument"):
        load_config(f"{tmp_path / 'noarg.py'}:tiny")


def test_json_round_trip_and_diff(exp, tmp_path):
    config = load_config(f"{exp}:tiny", ["train.steps=10"])
    text = config_to_json(config)
    assert json.loads(text)["model"]["dims"] == [64, 128]
    back = config_from_json(text)
    assert back.is_locked and back.model.dims == (64, 128) and back.train.lr == 2e-4 and back.model.codebook is None
    assert back.to_dict() == config.to_dict()
    assert config_to_json(back) == text
    # resuming from the saved file with an override keeps types
    (tmp_path / "config.json").write_text(text)
    resumed = load_config_json(tmp_path / "config.json", ["train.steps=30", "model.dropout=0.5"])
    assert resumed.train.steps == 30 and resumed.model.dropout == 0.5
    with pytest.raises(ConfigError, match=r"train\.steps='x'"):
        load_config_json(tmp_path / "config.json", ["train.steps=x"])
    diff = config_diff(config, resumed, ignore=["train.steps"])
    assert diff == {"model.dropout": (0.1, 0.5)}
    with pytest.raises(ConfigError, match="not valid JSON"):
        config_from_json("{", source="x.json")


def test_non_json_values_are_named():
    c = ConfigDict({"a": {"f": float("nan")}})
    with pytest.raises(ConfigError, match=r"a\.f"):
        config_to_json(c)
    c = ConfigDict({"b": {"obj": object()}})
    with pytest.raises(ConfigError, match=r"b\.obj"):
        config_to_json(c)


def test_base_config_fields():
    c = base_config()
    for key in ("steps", "batch_size", "seed", "log_every", "ckpt_every", "keep_checkpoints", "eval_every",
                "best_metric", "best_mode"):  # fmt: skip
        assert key in c.train
    assert set(c.data.keys()) == {"path", "split", "eval_split", "window", "stride", "normalize"}
    assert c.data.window == 80 and c.data.stride == 20
    apply_overrides(c, ["data.path=/x"])
    assert c.data.path == "/x"
