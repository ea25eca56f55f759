"""The ``cv`` command's options as given, and the cross-validation they ask for (:func:`cross_validate`).

The module imports nothing heavy at the top: the command line reads :func:`parse_trials` from it before it knows
whether the run needs the rest.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dlfd_lightning.core.errors import DatasetError

if TYPE_CHECKING:
    from dlfd_lightning.apps.cv.config import CrossValidation


@dataclasses.dataclass(frozen=True)
class CvOptions:
    """The options of ``python -m dlfd_lightning cv``, as its parser gives them (see its ``--help``).

    Attributes:
        config: The recipe's fit config (None with ``compare``).
        compare: Finished cross-validations' folders to print side by side instead of running one.
        scheme: ``shuffled`` or ``forward`` (see :class:`~dlfd_lightning.apps.cv.config.CrossValidation`).
        folds: Outer folds of the shuffled scheme.
        block: Trials per forward fold, and per row of the drift table.
        first: Trials before the forward scheme's first test block.
        trials: The trials the folds partition, as :func:`parse_trials` reads them (None: the config's).
        seed: Seed of the folds' draw.
        val_trials: Validation trials of each fold (None: :func:`~dlfd_lightning.apps.cv.config.default_val_trials`).
        blank: Also train on blanked images.
        encoder_config: The encoder's fit config to retrain in every fold (None: its zoo entry's).
        encoders_from: An earlier cv folder of the same folds whose fold encoders are read.
        only_folds: The folds to run alone, as :func:`parse_trials` reads them (None: all).
        out: The output folder (None: ``outputs/cv/<config name>``, ``-forward`` for the forward scheme).
    """

    config: str | None = None
    compare: Sequence[str] | None = None
    scheme: str = "shuffled"
    folds: int = 5
    block: int = 10
    first: int = 20
    trials: str | None = None
    seed: int = 0
    val_trials: int | None = None
    blank: bool = False
    encoder_config: str | None = None
    encoders_from: str | None = None
    only_folds: str | None = None
    out: str | None = None


def parse_trials(text: str) -> list[int]:
    """``1-50``, ``1-10,12,14-20`` or a YAML list ``[1, 2, 3]`` -> the trial numbers.

    Raises:
        DatasetError: Naming the text when it is none of these.
    """
    import yaml

    value: Any = yaml.safe_load(text) if text.strip().startswith("[") else None
    if isinstance(value, list) and all(isinstance(v, int) for v in value):
        return sorted(set(value))
    numbers: set[int] = set()
    try:
        for part in text.split(","):
            first, dash, last = part.strip().partition("-")
            numbers.update(range(int(first), int(last) + 1) if dash else [int(first)])
    except ValueError:
        raise DatasetError(f"--trials {text!r}: give a range (1-50), a list (1-10,12) or [1, 2, 3]") from None
    return sorted(numbers)


def cross_validate(options: CvOptions, overrides: Mapping[str, Any]) -> None:
    """Print the comparison of ``options.compare``'s folders, or run the cross-validation the options ask for.

    Raises:
        DatasetError: For a config, trial list or fold that cannot be used (see :func:`cross_validation`).
    """
    if options.compare:
        from dlfd_lightning.apps.cv.compare import compare

        print(compare([Path(d) for d in options.compare]))
        return
    from dlfd_lightning.apps.cv.run import run_cv

    run_cv(cross_validation(options, overrides))


def cross_validation(options: CvOptions, overrides: Mapping[str, Any]) -> CrossValidation:
    """The cross-validation ``options`` describe: the recipe and its encoder with ``overrides`` set, the folds.

    Args:
        options: The command's options (``config`` given).
        overrides: ``--SECTION.KEY VALUE`` overrides of the recipe (the shared ones set in the encoder's too).

    Raises:
        DatasetError: For a config that cannot be read, an encoder of unknown recipe, or bad trials.
    """
    from dlfd_lightning.apps.cv.config import (
        CrossValidation,
        apply_overrides,
        default_val_trials,
        encoder_recipe,
        forward_folds,
        read_fit_config,
    )
    from dlfd_lightning.datamodules.settings import flatten_settings

    if options.config is None:
        raise DatasetError("--config is required (or --compare DIR ...)")
    config = apply_overrides(read_fit_config(options.config, "--config"), overrides, shared_only=False)
    encoder = encoder_recipe(config, options.encoder_config, f"--config {options.config}")
    if encoder is not None:
        encoder = apply_overrides(encoder, overrides, shared_only=True)
    data = flatten_settings(config["data"])
    trials = _trials(config, options.trials)
    forward = options.scheme == "forward"
    folds = len(forward_folds(trials, options.block, options.first)) if forward else options.folds
    val_trials = options.val_trials if options.val_trials is not None else default_val_trials(data, len(trials), folds)
    return CrossValidation(
        config=config,
        encoder=encoder,
        trials=tuple(trials),
        folds=folds,
        seed=options.seed,
        val_trials=val_trials,
        blank=options.blank,
        out=Path(options.out or f"outputs/cv/{Path(options.config).stem}" + ("-forward" if forward else "")),
        source=Path(options.config).name,
        encoders_from=Path(options.encoders_from) if options.encoders_from else None,
        only=tuple(parse_trials(options.only_folds)) if options.only_folds is not None else None,
        scheme=options.scheme,
        block=options.block,
        first=options.first,
    )


def _trials(config: Mapping[str, Any], text: str | None) -> list[int]:
    """The trials the folds partition: ``text``'s, else every trial the config's split lists, else its source's."""
    from dlfd_lightning.datamodules.settings import configured_source, flatten_settings

    if text is not None:
        return parse_trials(text)
    data = flatten_settings(config["data"])
    listed = [data.get(k) for k in ("train_trials", "val_trials", "test_trials")]
    if all(isinstance(v, list) for v in listed):
        return sorted({int(t) for part in listed for t in (part or [])})
    return list(data.get("trials") or configured_source(config["data"]).trials())
