"""The ``--KEY VALUE`` overrides that the benchmark and cross-validation commands pass into their configs."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any


def parse_overrides(parser: argparse.ArgumentParser, rest: Sequence[str]) -> dict[str, Any]:
    """``--data.source.root ROOT --trainer.max_epochs 1`` -> ``{"data.source.root": "ROOT", ...}``, values as YAML.

    Exits through ``parser.error`` (usage and status 2) when ``rest`` is not a list of ``--KEY VALUE`` pairs.
    """
    import yaml

    if len(rest) % 2 or not all(k.startswith("--") for k in rest[::2]):
        parser.error(f"overrides are --KEY VALUE pairs, got {list(rest)}")
    return {key.removeprefix("--"): yaml.safe_load(value) for key, value in zip(rest[::2], rest[1::2], strict=True)}
