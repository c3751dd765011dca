"""The one config loader: nested dicts (a JSON file, a checkpoint header) to frozen dataclasses.

Every config class of the project (LOPR's, the baselines', a trainer's) is a frozen dataclass
and is built from a dict by :func:`from_dict`, so the rules are the same everywhere:

- a field given as a list becomes a tuple (recursively: a list of lists, a tuple of tuples);
- a field given as a dict whose declared type, or whose base value, is a dataclass becomes that
  dataclass, its fields merged over the base value's (so ``{"camera": {"latent_size": 8}}``
  changes one field of the camera config and keeps the others);
- an unknown field is a :class:`ConfigError` naming it (dotted for nested configs,
  ``camera.latnet_size``) and the file or argument it came from; so is a value the class's
  ``__post_init__`` refuses (``TypeError`` / ``ValueError``).

Values derived from fields (an autoencoder's input size, the predictor's latent shapes) are
properties of the config classes, never fields, so they cannot disagree with what they derive
from.

API::

    cfg = from_dict(LoprConfig, json.load(f), where="run.json")             # defaults as base
    cfg = from_dict(LoprConfig, {"predictor": {"d_embed": 64}}, "run.json", base=CPU)
"""
from __future__ import annotations

import dataclasses
import typing
from typing import Any, Mapping, TypeVar

from ogmbench.errors import TrainingError

__all__ = ["ConfigError", "from_dict", "to_dict", "jsonable"]

T = TypeVar("T")


class ConfigError(TrainingError, TypeError):
    """A config dict with an unknown field or a value its class refuses. The message starts
    with the file or argument the dict came from. (A ``TypeError`` too, as a constructor
    given an unknown keyword raises, so model constructors report it as a bad config.)"""


def _tuples(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return tuple(_tuples(v) for v in value)
    return value


def _field_types(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - an annotation that does not resolve: no nested types
        return {}


def from_dict(cls: type[T], data: Mapping[str, Any] | T, where: str = "config",
              base: T | None = None, _prefix: str = "") -> T:
    """``cls`` (a frozen dataclass) from a dict of its fields, merged over ``base``.

    :param data: field name -> value (see the module docstring for lists and nested dicts), or
        an instance of ``cls`` (returned as it is).
    :param where: the file or argument ``data`` came from; every error message starts with it.
    :param base: the instance whose values the dict overrides; default: ``cls``'s defaults.
    :raises ConfigError: an unknown field, or a value the class refuses.
    """
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {_prefix.rstrip('.') or cls.__name__} must be an object of "
                          f"{cls.__name__} fields, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown config field(s) "
                          f"{', '.join(_prefix + k for k in unknown)}; {cls.__name__} fields: "
                          f"{', '.join(names)}")
    types = _field_types(cls)
    values = {}
    for key, value in data.items():
        current = getattr(base, key) if base is not None else _default(cls, key)
        nested = types.get(key)
        if not (isinstance(nested, type) and dataclasses.is_dataclass(nested)):
            nested = type(current) if dataclasses.is_dataclass(current) else None
        if nested is not None and value is not None and not isinstance(value, nested):
            value = from_dict(nested, value, where, base=current if isinstance(current, nested)
                              else None, _prefix=f"{_prefix}{key}.")
        values[key] = _tuples(value)
    try:
        if base is not None:
            return dataclasses.replace(base, **values)
        return cls(**values)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{where}: {exc}") from None


def _default(cls: type, name: str) -> Any:
    """The default of field ``name`` of ``cls`` (None when it has none)."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def jsonable(value: Any) -> Any:
    """``value`` with every tuple, at any depth of dicts and lists, made a list (JSON-ready)."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


def to_dict(config: Any) -> dict[str, Any]:
    """A config's fields as plain JSON values (nested dicts, tuples as lists); the inverse of
    :func:`from_dict`."""
    return jsonable(dataclasses.asdict(config))
