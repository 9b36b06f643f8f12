"""Experiment configs: ml_collections ``get_config(arg)`` files, command-line overrides, JSON round trip.

An experiment file (``experiments/<stage>/<name>.py``) defines ``get_config(arg=None)`` returning a
``ConfigDict`` that extends :func:`base_config`; ``arg`` selects a variant (``"tiny"`` shrinks it for CPU).
``load_config("experiments/tokenizer/ours.py:tiny", ["train.steps=10"])`` imports the file by path, builds the
config, applies the overrides with type checking and returns it locked (no new keys can be added by mistake).

The config is saved beside the run as ``config.json`` (:func:`config_to_json`) and read back with
:func:`config_from_json` when a run is resumed without ``--config``.
"""

from __future__ import annotations

import ast
import importlib.util
import inspect
import json
import math
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import ml_collections
from ml_collections import ConfigDict

OVERRIDE_PREFIX = "--config."


class ConfigError(ValueError):
    """A config file or override that cannot be used; the message names the file or key and the problem."""


def base_config() -> ConfigDict:
    """The fields the generic training loop and ``train_main`` read; experiment configs extend it.

    train.steps             total optimiser steps of the run (the final ``state.step``); may change on resume
    train.batch_size        windows per step (global, split over the devices: must divide the device count)
    train.seed              base seed: parameter init, step keys (``fold_in(key, step)``) and data order
    train.log_every         steps between scalar logs (TensorBoard + metrics.jsonl); the only host syncs
    train.ckpt_every        steps between checkpoints (one is also written at the end and on SIGINT/SIGTERM)
    train.keep_checkpoints  how many of the latest checkpoints to keep on disk
    train.eval_every        steps between evaluations (0: only at the end); the stage's eval function decides
                            what runs
    train.best_metric       logged name (e.g. "eval/loss") whose best value and step the checkpoints record
                            ("" for none)
    train.best_mode         "min" or "max" for best_metric
    data.path               dataset folder (scemos_jax.data.format); required
    data.split              split the training windows come from
    data.eval_split         split an evaluation function should use
    data.window             window length in frames (20 fps); the paper uses 80
    data.stride             frames between window starts
    data.normalize          z-normalise features with the dataset's train statistics
    """
    c = ConfigDict()
    c.train = ConfigDict(
        {
            "steps": 1000,
            "batch_size": 64,
            "seed": 0,
            "log_every": 50,
            "ckpt_every": 1000,
            "keep_checkpoints": 3,
            "eval_every": 0,
            "best_metric": "",
            "best_mode": "min",
        }
    )
    c.data = ConfigDict(
        {"path": "", "split": "train", "eval_split": "val", "window": 80, "stride": 20, "normalize": True}
    )
    return c


# --------------------------------------------------------------------------------------------------------------
# Loading


def _import_file(path: Path):
    name = f"_scemos_config_{abs(hash(str(path.resolve())))}"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"{path}: cannot be imported as a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up by name
    try:
        spec.loader.exec_module(module)
    except Exception:
        sys.modules.pop(name, None)
        raise
    return module


def split_config_spec(spec: str) -> tuple[Path, str | None]:
    """``"dir/file.py:arg"`` -> (Path("dir/file.py"), "arg"); no ``:`` -> (path, None)."""
    text = str(spec)
    path, sep, arg = text.rpartition(":")
    if not sep or not path.endswith(".py"):  # a ':' inside the path itself (rare) with no argument
        return Path(text), None
    return Path(path), arg


def load_config(spec: str | Path, overrides: Iterable[str] = ()) -> ConfigDict:
    """Imports a config file by path, calls its ``get_config(arg)``, applies overrides, returns it locked.

    ``spec`` is ``FILE`` or ``FILE:ARG``; ``get_config`` is called with ``ARG`` (or None when absent; a
    ``get_config()`` without parameters is called without one when no ARG is given). ``overrides`` are
    ``key=value`` or ``--config.key=value`` strings, see :func:`apply_overrides`.
    """
    path, arg = split_config_spec(spec)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    module = _import_file(path)
    get_config = getattr(module, "get_config", None)
    if not callable(get_config):
        raise ConfigError(f"{path}: defines no get_config(arg) function")
    params = inspect.signature(get_config).parameters
    if not params:
        if arg is not None:
            raise ConfigError(f"{path}: get_config() takes no argument but {arg!r} was given after ':'")
        config = get_config()
    else:
        config = get_config(arg)
    if not isinstance(config, ConfigDict):
        raise ConfigError(f"{path}: get_config returned {type(config).__name__}, expected an ml_collections ConfigDict")
    apply_overrides(config, overrides, source=str(path))
    config.lock()
    return config


# --------------------------------------------------------------------------------------------------------------
# Overrides


def _parse_bool(text: str, key: str) -> bool:
    low = text.strip().lower()
    if low in ("true", "1", "yes"):
        return True
    if low in ("false", "0", "no"):
        return False
    raise ConfigError(f"config override {key}={text!r}: expected a boolean (true/false)")


def _parse_int(text: str, key: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise ConfigError(f"config override {key}={text!r}: expected an integer") from None


def _parse_float(text: str, key: str) -> float:
    try:
        return float(text.strip())
    except ValueError:
        raise ConfigError(f"config override {key}={text!r}: expected a number") from None


def _parse_literal(text: str, key: str):
    try:
        return ast.literal_eval(text.strip())
    except (ValueError, SyntaxError):
        raise ConfigError(f"config override {key}={text!r}: not a Python literal") from None


def _coerce(value, like, key: str, text: str):
    """``value`` (parsed) converted to the type of the existing ``like``; error naming the key otherwise."""
    if like is None:
        return value
    if isinstance(like, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(like, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(like, float):
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif isinstance(like, str):
        if isinstance(value, str):
            return value
    elif isinstance(like, tuple | list):
        if isinstance(value, tuple | list):
            if len(like) and len(value):
                value = [_coerce(v, like[0], f"{key}[{i}]", text) for i, v in enumerate(value)]
            return type(like)(value)
    elif isinstance(like, dict):
        if isinstance(value, dict):
            return value
    else:
        if isinstance(value, type(like)):
            return value
    raise ConfigError(
        f"config override {key}={text!r}: the field is {type(like).__name__} ({like!r}), got {type(value).__name__}"
    )


def _parse_for_type(text: str, field_type, key: str):
    if field_type is bool:
        return _parse_bool(text, key)
    if field_type is int:
        return _parse_int(text, key)
    if field_type is float:
        return _parse_float(text, key)
    if field_type is str:
        return text
    return _parse_literal(text, key)


def parse_override(item: str) -> tuple[str, str]:
    """``"--config.a.b=3"`` or ``"a.b=3"`` -> ("a.b", "3")."""
    text = item[len(OVERRIDE_PREFIX) :] if item.startswith(OVERRIDE_PREFIX) else item
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"config override {item!r}: expected key=value (e.g. --config.train.steps=100)")
    return key, value


def apply_overrides(config: ConfigDict, overrides: Iterable[str], source: str = "config") -> ConfigDict:
    """Sets ``key=value`` overrides in place, each parsed as the type of the field it replaces.

    Keys are dotted paths of existing fields (``train.steps``); an unknown key, a group (a whole sub-config)
    or a value of the wrong type raises :class:`ConfigError` naming the key. Integers are accepted for float
    fields; booleans are true/false/1/0; tuples and lists are Python literals (``"(64, 128)"``); a field that
    is None takes any literal (or the raw text when it is not one).
    """
    for item in overrides:
        key, text = parse_override(item)
        parts = key.split(".")
        parent = config
        for i, part in enumerate(parts[:-1]):
            child = parent.get(part) if isinstance(parent, ConfigDict) else None
            if not isinstance(child, ConfigDict):
                where = ".".join(parts[: i + 1])
                raise ConfigError(f"config override {key}: {source} has no group {where!r}")
            parent = child
        leaf = parts[-1]
        if leaf not in parent:
            known = ", ".join(sorted(parent.keys()))
            group = ".".join(parts[:-1]) or "the top level"
            raise ConfigError(f"config override {key}: unknown key in {source} (fields of {group}: {known})")
        like = parent[leaf]
        if isinstance(like, ConfigDict):
            raise ConfigError(f"config override {key}: is a group of fields; set its fields one by one")
        field_type = parent.get_type(leaf)
        if like is None and field_type is type(None):
            try:
                value = ast.literal_eval(text.strip())
            except (ValueError, SyntaxError):
                value = text
        else:
            if like is None:  # a typed placeholder
                value = _parse_for_type(text, field_type, key)
                like = value if field_type in (bool, int, float, str) else None
            else:
                value = _parse_for_type(text, type(like), key)
            value = _coerce(value, like, key, text)
        try:
            parent[leaf] = value
        except (TypeError, ValueError) as e:
            raise ConfigError(f"config override {key}={text!r}: {e}") from None
    return config


# --------------------------------------------------------------------------------------------------------------
# JSON


def _jsonable(value, key: str):
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, f"{key}.{k}" if key else str(k)) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_jsonable(v, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"config field {key}: {value} cannot be stored in JSON")
        return value
    raise ConfigError(f"config field {key}: {type(value).__name__} value {value!r} cannot be stored in JSON")


def config_to_dict(config: ConfigDict | Mapping) -> dict:
    """Plain nested dict of JSON types (references resolved, tuples as lists)."""
    d = config.to_dict() if isinstance(config, ConfigDict) else dict(config)
    return _jsonable(d, "")


def config_to_json(config: ConfigDict | Mapping) -> str:
    """Canonical JSON text (sorted keys) of a config; tuples are stored as lists."""
    return json.dumps(config_to_dict(config), indent=1, sort_keys=True) + "\n"


def _tuples(value):
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def config_from_json(text: str, source: str = "config.json") -> ConfigDict:
    """The config of :func:`config_to_json` text, locked; JSON lists come back as tuples."""
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{source}: not valid JSON ({e})") from None
    if not isinstance(d, dict):
        raise ConfigError(f"{source}: expected a JSON object, got {type(d).__name__}")
    config = ml_collections.ConfigDict(_tuples(d))
    config.lock()
    return config


def load_config_json(path: str | Path, overrides: Iterable[str] = ()) -> ConfigDict:
    """Reads a saved ``config.json`` and applies overrides (as :func:`load_config`); returns it locked."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: saved config not found")
    config = config_from_json(path.read_text(), source=str(path))
    apply_overrides(config, overrides, source=str(path))
    return config


def flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (leaves only; an empty group is a leaf ``{}``)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


ABSENT = "<absent>"  # config_diff's value of a key one side lacks


def config_diff(a: ConfigDict | Mapping, b: ConfigDict | Mapping, ignore: Iterable[str] = ()) -> dict[str, tuple]:
    """Dotted keys whose values differ between two configs -> (value in a, value in b); missing: ``<absent>``."""
    fa, fb = flatten(config_to_dict(a)), flatten(config_to_dict(b))
    ignore = set(ignore)
    return {
        k: (fa.get(k, ABSENT), fb.get(k, ABSENT))
        for k in sorted(set(fa) | set(fb))
        if k not in ignore and fa.get(k, ABSENT) != fb.get(k, ABSENT)
    }
