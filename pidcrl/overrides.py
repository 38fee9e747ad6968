"""``key=value`` overrides of nested config dataclasses (for every config of pidcrl)."""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Sequence

__all__ = ["ConfigError", "apply_overrides", "config_from_dict"]


class ConfigError(ValueError):
    """A user-facing configuration mistake; the message names the fix."""


def config_from_dict(cls, data: dict[str, Any]):
    """Builds the dataclass ``cls`` from a (JSON) dict, nested dataclasses included, lists as
    tuples; an unknown key raises :class:`ConfigError` naming the closest known one."""
    data = dict(data)
    kwargs = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.5)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown key {key!r} for {cls.__name__}.{hint} Known: {', '.join(fields)}")
        default = fields[key].default_factory() if fields[key].default_factory is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = config_from_dict(type(default), value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _parse_value(text: str, current: Any) -> Any:
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {text!r}")
    if isinstance(current, int):
        return int(float(text)) if "e" in text.lower() else int(text)
    if isinstance(current, float):
        return float(text)
    if isinstance(current, tuple):
        kind = float if any(isinstance(v, float) for v in current) else int
        return tuple(kind(v) for v in text.strip("()[] ").split(",") if v.strip())
    return text


def apply_overrides(cfg, overrides: Sequence[str]) -> TrainConfig:
    """Applies ``"key=value"`` overrides (``"agent.batch_size=128"``, ``"agent.hidden=512,512,512"``).

    Raises:
        ConfigError: for a malformed override, an unknown key (suggesting the closest) or a
            value of the wrong type.
    """
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value (for example total_steps=5000)")
        key, text = item.split("=", 1)
        *path, leaf = key.strip().split(".")
        target = cfg
        for part in path:
            names = [f.name for f in dataclasses.fields(target)]
            if part not in names or not dataclasses.is_dataclass(getattr(target, part)):
                raise ConfigError(_unknown(key, cfg))
            target = getattr(target, part)
        names = [f.name for f in dataclasses.fields(target)]
        if leaf in names and dataclasses.is_dataclass(getattr(target, leaf)) and hasattr(getattr(target, leaf), "preset"):
            setattr(target, leaf, type(getattr(target, leaf)).preset(text.strip()))  # a named setting: mask=path
            continue
        if leaf not in names or dataclasses.is_dataclass(getattr(target, leaf)):
            raise ConfigError(_unknown(key, cfg))
        try:
            setattr(target, leaf, _parse_value(text.strip(), getattr(target, leaf)))
        except ValueError as err:
            raise ConfigError(f"bad value for {key}: {err}") from None
    return cfg


def _all_keys(obj, prefix="") -> list[str]:
    keys = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            keys += _all_keys(value, prefix + f.name + ".")
        else:
            keys.append(prefix + f.name)
    return keys


def _unknown(key: str, cfg) -> str:
    known = _all_keys(cfg)
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.5)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    return f"unknown config key {key!r}.{hint} Known keys: {', '.join(known)}"
