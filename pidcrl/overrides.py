"""``key=value`` overrides of nested config dataclasses (for every config of pidcrl)."""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import typing
from dataclasses import dataclass
from typing import Any, Sequence

__all__ = ["ConfigError", "apply_overrides", "config_from_dict", "Range", "check_numbers", "FINITE", "POSITIVE",
           "NON_NEGATIVE", "AT_LEAST_ONE", "UNIT", "SEED"]


class ConfigError(ValueError):
    """A user-facing configuration mistake; the message names the fix."""


@dataclass(frozen=True)
class Range:
    """The accepted values of one numeric config key: an interval, unbounded where ``low`` or
    ``high`` is ``None``, each end closed unless ``open_low``/``open_high``."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False

    def __contains__(self, value: float) -> bool:
        above = self.low is None or (value > self.low if self.open_low else value >= self.low)
        below = self.high is None or (value < self.high if self.open_high else value <= self.high)
        return above and below

    def __str__(self) -> str:
        if self.low is None and self.high is None:
            return ""
        if self.high is None:
            return f"{'>' if self.open_low else '>='} {self.low}"
        if self.low is None:
            return f"{'<' if self.open_high else '<='} {self.high}"
        return f"in {'(' if self.open_low else '['}{self.low}, {self.high}{')' if self.open_high else ']'}"


FINITE = Range()
POSITIVE = Range(0, open_low=True)
NON_NEGATIVE = Range(0)
AT_LEAST_ONE = Range(1)
UNIT = Range(0, 1)
#: numpy's seed range
SEED = Range(0, 2**32 - 1)


def _numeric_kind(hint) -> tuple[type, bool] | None:
    """``(int or float, whether a tuple of them)`` for a numeric field's type hint, else ``None``."""
    if hint is int or hint is float:
        return hint, False
    args = [a for a in typing.get_args(hint) if a is not Ellipsis]
    if typing.get_origin(hint) is tuple and args and all(a in (int, float) for a in args):
        return (float if float in args else int), True
    return None


def _number_ok(value: Any, kind: type, accepted: Range) -> bool:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral if kind is int else numbers.Real):
        return False
    return math.isfinite(value) and value in accepted


def check_numbers(config, prefix: str = "", **ranges: Range) -> None:
    """Checks every numeric field (``int``, ``float`` and tuples of them) of the dataclass
    ``config``: finite, an integer where the field is one, and inside its :class:`Range` in
    ``ranges``. Every config's ``validate`` calls it, so that no value reaches torch or numpy
    unchecked.

    Args:
        config: a config dataclass.
        prefix: the config's key prefix in messages (``"agent."``).
        **ranges: the accepted range of each numeric field, by name (every numeric field must
            have one).

    Raises:
        ConfigError: naming the key, its accepted range and the value given.
        TypeError: a numeric field without a declared range (a bug of the config class).
    """
    hints = typing.get_type_hints(type(config))
    numeric = {f.name: kind for f in dataclasses.fields(config) if (kind := _numeric_kind(hints[f.name]))}
    if set(numeric) != set(ranges):
        raise TypeError(f"{type(config).__name__}: declare the range of every numeric field; missing "
                        f"{sorted(set(numeric) - set(ranges))}, not numeric fields {sorted(set(ranges) - set(numeric))}")
    for name, (kind, is_tuple) in numeric.items():
        value, accepted, key = getattr(config, name), ranges[name], prefix + name
        values = value if is_tuple and isinstance(value, (tuple, list)) else [value]
        if (is_tuple and values is not value) or not all(_number_ok(v, kind, accepted) for v in values):
            bound = f" {accepted}" if str(accepted) else ""
            if is_tuple:
                need = f"{'integers' if kind is int else 'finite numbers'}{bound}"
                example = f"<{'integers' if kind is int else 'numbers'}{bound}, comma-separated>"
            else:
                need = f"{'an integer' if kind is int else 'a finite number'}{bound}"
                example = f"<{'an integer' if kind is int else 'a number'}{bound}>"
            raise ConfigError(f"{key} must be {need}, got {value!r}; set {key}={example}")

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


def apply_overrides(cfg, overrides: Sequence[str]):
    """Applies ``"key=value"`` overrides (``"agent.batch_size=128"``, ``"agent.hidden=512,512,512"``)
    to any config dataclass, in place, and returns it. A nested section whose class has a
    ``preset(name)`` classmethod may be set by name (``mask=path``: :class:`~pidcrl.palette.MaskConfig`).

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
