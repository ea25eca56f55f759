"""Settings in groups: the moves between the flat names of earlier releases and the grouped form.

The DataModule (``datamodules/settings.py``) and the tasks (``tasks/settings.py``) keep their settings in
frozen dataclasses, one per group, and a table of every flat name of earlier releases: ``{flat name: (group,
field)}``. This module is the one mechanism both use to refuse a flat key a user wrote (naming its grouped key),
to read the flat mappings the package wrote itself in groups (checkpoints of earlier releases), to flatten a
mapping into one namespace to merge in, and to store settings as plain data.
"""

from __future__ import annotations

import dataclasses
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
    strict: bool = True,
) -> dict[str, Any]:
    """``mapping`` with its groups as dicts, and the flat keys of ``flat_keys`` refused (or, not strict, moved in).

    Groups (given as mappings or dataclasses) become dicts; every other key is kept as it is (for the caller or
    the parser to judge). What a user writes (a config, a flag, a task's arguments) is strict: the flat names of
    0.x were removed in 1.0, and one is an error naming its grouped key. What the package wrote itself is not:
    a checkpoint or a zoo entry of an earlier release, and the flat namespace the benchmark and
    cross-validation merge their settings in (:func:`flatten`), are moved into their groups.

    Args:
        mapping: Settings, grouped (or flat, not strict).
        flat_keys: The flat names, each to its (group, field).
        where: What the mapping is, named in every message (``the config: data``).
        see: The module that documents the groups, named in the error.
        error: The exception of bad input (the caller's kind).
        strict: Whether a flat key is an error (else it is moved into its group).

    Raises:
        error: If a flat key is given and ``strict``; if one setting is given both flat and grouped with
            different values, or a group that a flat key joins is not a mapping.
    """
    flat = [key for key in mapping if key in flat_keys]
    if flat and strict:
        moves = ", ".join(f"{key} as {'.'.join(flat_keys[key])}" for key in flat)
        raise error(f"{where}: the flat settings of 0.x were removed in 1.0: write {moves} (see {see})")
    groups = {group for group, _ in flat_keys.values()}
    grouped = {k: _fields(v) if k in groups else v for k, v in mapping.items() if k not in flat_keys}
    for key in flat:
        group, field = flat_keys[key]
        values = grouped.setdefault(group, {})
        if not isinstance(values, dict):
            raise error(f"{where}: {group} must be a mapping of settings, got {values!r}")
        if field in values and values[field] != mapping[key]:
            raise error(f"{where}: {key} and {group}.{field} are one setting; give it once, as {group}.{field}")
        values[field] = mapping[key]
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
