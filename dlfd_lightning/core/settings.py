"""Settings in groups: the moves between the flat names of earlier releases and the grouped form.

The DataModule (``datamodules/settings.py``) and the tasks (``tasks/settings.py``) keep their settings in
frozen dataclasses, one per group, and a table of every flat name of earlier releases: ``{flat name: (group,
field)}``. This module is the one mechanism both use to read an old flat mapping in groups (with a
:class:`DeprecationWarning` naming the new keys), to flatten a mapping back into one namespace, and to store
settings as plain data.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping
from typing import Any

FlatKeys = Mapping[str, tuple[str, str]]
"""Flat name of an earlier release -> its (group, field) now."""


def as_plain(value: Any) -> Any:
    """Settings as plain data (dicts, lists, scalars): checkpoints are read with ``weights_only=True``."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: as_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [as_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: as_plain(v) for k, v in value.items()}
    return value


def _fields(value: Any) -> Any:
    """A group's value as a dict of its fields (a dataclass or a mapping), else the value as it is."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    return dict(value) if isinstance(value, Mapping) else value


def group_flat(
    mapping: Mapping[str, Any],
    flat_keys: FlatKeys,
    where: str,
    see: str,
    error: type[Exception] = ValueError,
    warn: bool = True,
    stacklevel: int = 2,
) -> dict[str, Any]:
    """``mapping`` with its flat keys of ``flat_keys`` moved into their groups.

    Groups (given as mappings or dataclasses) become dicts; every other key is kept as it is (for the caller or
    the parser to judge). A flat key warns once per mapping (:class:`DeprecationWarning`, unless ``warn`` is
    False), naming the new keys and ``see``, the module that documents them.

    Args:
        mapping: Settings, flat, grouped or both.
        flat_keys: The flat names to move, each to its (group, field).
        where: What the mapping is, named in every message (``the config: data``).
        see: The module that documents the groups, named in the warning.
        error: The exception of a conflict (the caller's kind of bad input).
        warn: Whether a flat key warns.
        stacklevel: The warning's stack level, from this function's caller.

    Raises:
        error: If one setting is given both flat and grouped with different values, or a group that a flat
            key joins is not a mapping.
    """
    groups = {group for group, _ in flat_keys.values()}
    grouped = {k: _fields(v) if k in groups else v for k, v in mapping.items() if k not in flat_keys}
    moved = []
    for key, value in mapping.items():
        if key not in flat_keys:
            continue
        group, field = flat_keys[key]
        values = grouped.setdefault(group, {})
        if not isinstance(values, dict):
            raise error(f"{where}: {group} must be a mapping of settings, got {values!r}")
        if field in values and values[field] != value:
            raise error(f"{where}: {key} and {group}.{field} are one setting; give it once, as {group}.{field}")
        values[field] = value
        moved.append(f"{key} -> {group}.{field}")
    if moved and warn:
        warnings.warn(
            f"{where}: flat settings are deprecated (the settings come in groups now); read as "
            f"{', '.join(moved)}. Write them in groups (see {see}).",
            DeprecationWarning,
            stacklevel=stacklevel + 1,
        )
    return grouped


def flatten(mapping: Mapping[str, Any], flat_keys: FlatKeys) -> dict[str, Any]:
    """``mapping`` as flat keys, one namespace to merge and compare in: the inverse of :func:`group_flat`.

    A group (a mapping or a dataclass) and a dotted key (``split.seed``) give each field under its flat name
    (``split_seed``; a field no flat name has keeps ``group.field``); every other key passes through.
    """
    names = {where: flat for flat, where in flat_keys.items()}
    groups = {group for group, _ in flat_keys.values()}
    flat: dict[str, Any] = {}
    for key, value in mapping.items():
        group, dot, field = key.partition(".")
        if dot and group in groups:
            flat[names.get((group, field), key)] = value
        elif key in groups and isinstance(_fields(value), dict):
            flat.update({names.get((key, f), f"{key}.{f}"): v for f, v in _fields(value).items()})
        else:
            flat[key] = value
    return flat
