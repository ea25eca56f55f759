"""The typed fields of a JSON object read from a file: each read checked, each error naming the file and the field.

What :mod:`~dlfd_lightning.io.zoo_entry` reads ``entry.json`` with; torch-free, like it.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Final

from dlfd_lightning.core.errors import CheckpointError

_REQUIRED: Final[Any] = object()
"""The default of a field that must be there."""

_SHA256: Final = re.compile(r"[0-9a-f]{64}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)  # JSON's true is no window size


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_str(value: Any) -> bool:
    return isinstance(value, str)


def _is_strs(value: Any) -> bool:
    return isinstance(value, list) and all(map(_is_str, value))


def _is_str_pairs(value: Any) -> bool:
    return isinstance(value, list) and all(_is_strs(row) and len(row) == 2 for row in value)


class Fields:
    """The fields of one JSON object of ``source`` at ``prefix`` (``card.table.``), read one by one.

    Every read names the field it takes; :meth:`no_others` then refuses the fields nobody read (a misspelt
    optional field would otherwise be a silent default).
    """

    def __init__(self, data: Any, source: Path, prefix: str) -> None:
        self.source, self.prefix = source, prefix
        if not isinstance(data, Mapping):
            where = f"field {prefix.rstrip('.')!r}" if prefix else "the file"
            raise CheckpointError(f"{source}: {where} must be a JSON object, not {type(data).__name__}")
        self.data: Mapping[str, Any] = data
        self.read: set[str] = set()

    def fail(self, key: str, what: str) -> CheckpointError:
        """The error of field ``key``: the file, the field's full name, what is wrong."""
        return CheckpointError(f"{self.source}: field {self.prefix + key!r} {what}")

    def _get(self, key: str, kind: str, check: Callable[[Any], Any], default: Any) -> Any:
        self.read.add(key)
        if key not in self.data:
            if default is _REQUIRED:
                raise self.fail(key, f"is missing (it must be {kind})")
            return default
        value = self.data[key]
        if not check(value):
            raise self.fail(key, f"must be {kind}, not {json_name(value)} {value!r:.80}")
        return value

    def text(self, key: str, default: Any = _REQUIRED) -> str:
        """A string."""
        return str(self._get(key, "a string", _is_str, default))

    def markdown(self, key: str, default: Any = _REQUIRED) -> str:
        """Markdown: a string, or a list of strings (its lines: easier to read and edit in JSON)."""
        value = self._get(key, "a string or a list of strings", lambda v: _is_str(v) or _is_strs(v), default)
        return value if isinstance(value, str) else "\n".join(value)

    def optional_text(self, key: str, default: str | None = None) -> str | None:
        """A string or null."""
        value = self._get(key, "a string or null", lambda v: v is None or _is_str(v), default)
        return None if value is None else str(value)

    def sha256(self, key: str) -> str:
        """A hex sha256 digest (64 lowercase hex characters)."""
        digest = lambda v: _is_str(v) and _SHA256.fullmatch(v)  # noqa: E731
        value = self._get(key, "a sha256 (64 lowercase hex digits)", digest, _REQUIRED)
        return str(value)

    def integer(self, key: str) -> int:
        """An integer."""
        return int(self._get(key, "an integer", _is_int, _REQUIRED))

    def integers(self, key: str) -> tuple[int, ...]:
        """A list of integers."""
        value = self._get(key, "a list of integers", lambda v: isinstance(v, list) and all(map(_is_int, v)), _REQUIRED)
        return tuple(int(v) for v in value)

    def pair(self, key: str) -> tuple[int, int]:
        """A list of two integers (height, width)."""
        two_ints = lambda v: isinstance(v, list) and len(v) == 2 and all(map(_is_int, v))  # noqa: E731
        value = self._get(key, "a list of two integers", two_ints, _REQUIRED)
        return int(value[0]), int(value[1])

    def texts(self, key: str, default: Any = _REQUIRED) -> tuple[str, ...]:
        """A list of strings."""
        value = self._get(key, "a list of strings", _is_strs, default)
        return tuple(value)

    def text_pairs(self, key: str) -> tuple[tuple[str, str], ...]:
        """A list of [string, string] lists (a two-column table)."""
        value = self._get(key, "a list of [string, string] lists", _is_str_pairs, _REQUIRED)
        return tuple((str(a), str(b)) for a, b in value)

    def numbers(self, key: str, default: Any = _REQUIRED) -> dict[str, float]:
        """An object of numbers by name (figures), in the file's order."""
        numbers = lambda v: isinstance(v, Mapping) and all(map(_is_number, v.values()))  # noqa: E731
        value = self._get(key, "an object of numbers", numbers, default)
        return {str(k): float(v) for k, v in value.items()}

    def section(self, key: str) -> Fields:
        """A nested object, read field by field in turn."""
        value = self._get(key, "an object", lambda v: isinstance(v, Mapping), _REQUIRED)
        return Fields(value, self.source, f"{self.prefix}{key}.")

    def optional_section(self, key: str) -> Fields | None:
        """A nested object, or None for null or no field."""
        value = self._get(key, "an object or null", lambda v: v is None or isinstance(v, Mapping), None)
        return None if value is None else Fields(value, self.source, f"{self.prefix}{key}.")

    def no_others(self) -> None:
        """Refuse the fields no read asked for.

        Raises:
            CheckpointError: Naming the first unknown field and the known ones.
        """
        unknown = sorted(set(self.data) - self.read)
        if unknown:
            raise self.fail(unknown[0], f"is not a field of a zoo entry here (known: {', '.join(sorted(self.read))})")


def json_name(value: Any) -> str:
    """The JSON type of a decoded value, as a message names it."""
    names = {bool: "a boolean", int: "a number", float: "a number", str: "a string", list: "a list", dict: "an object"}
    return "null" if value is None else names.get(type(value), type(value).__name__)
