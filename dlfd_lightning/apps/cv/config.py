"""What a cross-validation runs: the recipe's fit config (and its encoder's), the folds, the overrides, checked."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
import yaml

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.settings import FLAT_KEYS, Split, flatten_settings, group_settings
from dlfd_lightning.io.zoo import zoo_dir

SHARED_GROUPS: Final = ("source", "synthetic", "loader")
"""Data groups an override sets in the encoder's recipe too: where the data is and how it is loaded."""
SHARED_FRAMES: Final = ("image_size", "grayscale")
"""Frame settings an override sets in the encoder's recipe too: the features are of the encoder's frames."""
STAGES: Final = ("val", "test")
"""The splits predicted in every fold: the validation trials (to choose on) and the held-out ones (scored)."""
SCHEMES: Final = ("shuffled", "forward")
"""How the folds are drawn: seeded random groups of trials, or blocks of consecutive trials each trained on the
trials recorded before it (:func:`forward_folds`)."""


@dataclasses.dataclass(frozen=True)
class CrossValidation:
    """A cross-validation by trial of one recipe.

    Attributes:
        config: The recipe's fit config (``trainer``, ``model``, ``data`` sections), overrides applied.
        encoder: The fit config of the recipe's stage 1, retrained in every fold (None: one stage).
        trials: The trials the folds partition.
        folds: How many outer folds.
        seed: Seed of the folds' draw and of each fold's validation draw.
        val_trials: Validation trials drawn from each fold's training trials (early stopping, the band).
        blank: Also train the recipe on blanked images (zero frames or features): the images' ablation.
        out: The output folder.
        source: Where the recipe came from, for messages.
        encoders_from: An earlier cross-validation's folder whose fold encoders this one reads instead of
            training its own (the same trials, folds, seed and validation trials): a stage-2 variant of a
            recipe costs its heads alone.
        only: Run and report these folds alone (0-based; None: every fold), for a costly setting measured
            on some folds; the report then covers their held-out trials only.
        scheme: ``shuffled`` (:func:`outer_folds`: each fold trains on every other trial) or ``forward``
            (:func:`forward_folds`: each fold trains on the trials recorded before it, as a deployed model meets
            the next demonstrations); ``folds`` is then the number of blocks.
        block: The trials of a block: a forward fold's test trials, and the rows of the report's drift table.
        first: The trials before a forward scheme's first test block, trained on alone by its first fold.
    """

    config: Mapping[str, Any]
    encoder: Mapping[str, Any] | None
    trials: tuple[int, ...]
    folds: int
    seed: int
    val_trials: int
    blank: bool
    out: Path
    source: str
    encoders_from: Path | None = None
    only: tuple[int, ...] | None = None
    scheme: str = "shuffled"
    block: int = 10
    first: int = 20

    def all_folds(self) -> list[list[int]]:
        """Every fold's held-out trials, by :attr:`scheme`."""
        if self.scheme == "forward":
            return forward_folds(self.trials, self.block, self.first)
        return outer_folds(self.trials, self.folds, self.seed)

    def held_out(self) -> dict[int, list[int]]:
        """The folds this run covers (every fold, or :attr:`only`) and each one's held-out trials.

        Raises:
            DatasetError: For a fold in :attr:`only` that does not exist.
        """
        folds = dict(enumerate(self.all_folds()))
        if self.only is None:
            return folds
        missing = sorted(set(self.only) - set(folds))
        if missing:
            raise DatasetError(f"--only_folds {missing}: the folds are 0 .. {len(folds) - 1}")
        return {k: folds[k] for k in sorted(set(self.only))}

    def split(self, fold: int) -> dict[str, list[int]]:
        """Fold ``fold``'s split: its held-out trials test; train and validation from the trials it may see."""
        held = self.all_folds()[fold]
        if self.scheme == "forward":
            return forward_split(self.trials, held, self.val_trials)
        return fold_split(self.trials, held, self.val_trials, self.seed, fold)

    def settings(self) -> dict[str, Any]:
        """What every row of the output folder is measured with (the folder's claim)."""
        return {
            "config": self.config,
            "encoder": self.encoder,
            "trials": list(self.trials),
            "folds": self.folds,
            "seed": self.seed,
            "val_trials": self.val_trials,
            "encoders_from": str(self.encoders_from) if self.encoders_from is not None else None,
            "scheme": self.scheme,
            **({"block": self.block, "first": self.first} if self.scheme == "forward" else {}),
        }

    def folds_of(self) -> dict[str, Any]:
        """What makes two cross-validations' folds the same: the trials, scheme, folds, seed, validation trials."""
        keys = ("trials", "folds", "seed", "val_trials", "scheme", "block", "first")
        return {k: v for k, v in self.settings().items() if k in keys}


def predictions_path(out: Path, fold: int, row: str, stage: str) -> Path:
    """Where the predictions of ``row`` in ``fold`` on ``stage``'s trials are kept."""
    return out / "predictions" / f"fold-{fold}-{row}-{stage}.npz"


def rule_path(out: Path, fold: int, row: str) -> Path:
    """Where the online rule that ``row``'s fit in ``fold`` shipped is kept (JSON)."""
    return out / "predictions" / f"fold-{fold}-{row}-online.json"


def outer_folds(trials: Sequence[int], folds: int, seed: int) -> list[list[int]]:
    """``trials`` in ``folds`` disjoint groups of (nearly) equal size, drawn by a seeded permutation; sorted."""
    if folds < 2 or folds > len(trials):
        raise DatasetError(f"--folds must lie in [2, {len(trials)}] (the number of trials), got {folds}")
    order = np.random.default_rng(seed).permutation(sorted(int(t) for t in trials))
    return [sorted(int(t) for t in part) for part in np.array_split(order, folds)]


def forward_folds(trials: Sequence[int], block: int, first: int) -> list[list[int]]:
    """Forward-in-time folds: after the ``first`` trials, blocks of ``block`` consecutive trials.

    Fold k tests its block (the last may be shorter) and trains on the trials before it alone.

    The trial numbers are taken as the order of recording (d-lfd's are), so every fold is scored as a user
    meets the next demonstrations: on trials recorded after everything it learnt from.

    Raises:
        DatasetError: If no block is left after ``first``, or a size is not positive.
    """
    ordered = sorted(int(t) for t in trials)
    if block < 1 or first < 1:
        raise DatasetError(f"--block and --first must be at least 1, got {block} and {first}")
    if first >= len(ordered):
        raise DatasetError(
            f"--first {first}: the forward scheme needs trials after the first {first} to test, and there are "
            f"{len(ordered)} ({ordered[0]}-{ordered[-1]})"
        )
    rest = ordered[first:]
    return [rest[k : k + block] for k in range(0, len(rest), block)]


def forward_split(trials: Sequence[int], held_out: Sequence[int], val_trials: int) -> dict[str, list[int]]:
    """A forward fold's split: train on the trials before ``held_out``, the latest ``val_trials`` of them validating.

    Validation is the newest record, not a draw: early stopping, the band's calibration and the online
    settings are then chosen on the trials most like the next ones, as a user would tune on the newest
    demonstrations before deploying; nothing after the block's first trial is seen.

    Raises:
        DatasetError: If too few trials come before the block.
    """
    pool = [t for t in sorted(int(t) for t in trials) if t < min(held_out)]
    if not 0 < val_trials < len(pool):
        raise DatasetError(
            f"--val_trials must lie in [1, {len(pool) - 1}] (the trials before the block {min(held_out)}-"
            f"{max(held_out)}), got {val_trials}"
        )
    return {"train_trials": pool[:-val_trials], "val_trials": pool[-val_trials:], "test_trials": sorted(held_out)}


def default_val_trials(data: Mapping[str, Any], trials: int, folds: int) -> int:
    """How many validation trials a fold draws when not told (at least one).

    As many as the config's flat ``data`` lists, else its ``val_fraction`` of a fold's training trials
    (``trials`` less one fold's).
    """
    listed = data.get("val_trials")
    if isinstance(listed, list):
        return len(listed)
    return max(1, round(float(data.get("val_fraction", Split().val_fraction)) * (trials - trials // folds)))


def fold_split(
    trials: Sequence[int], held_out: Sequence[int], val_trials: int, seed: int, fold: int
) -> dict[str, list[int]]:
    """The split of one fold: its held-out trials are the test split; validation is drawn from the rest.

    Raises:
        DatasetError: If too few trials are left to train on.
    """
    pool = sorted(set(trials) - set(held_out))
    if not 0 < val_trials < len(pool):
        raise DatasetError(
            f"--val_trials must lie in [1, {len(pool) - 1}] (a fold's training trials), got {val_trials}"
        )
    val = sorted(int(t) for t in np.random.default_rng([seed, fold]).permutation(pool)[:val_trials])
    train = [t for t in pool if t not in val]
    return {"train_trials": train, "val_trials": val, "test_trials": sorted(held_out)}


def read_fit_config(path: str | Path, what: str) -> dict[str, Any]:
    """A fit config's ``seed_everything``, ``trainer``, ``model`` and ``data`` sections (data grouped).

    Raises:
        DatasetError: Naming the file when it cannot be read or is not a fit config.
    """
    try:
        content = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as err:
        raise DatasetError(f"{what} {path}: cannot read it ({err})") from err
    if not isinstance(content, dict) or not isinstance(content.get("model"), dict):
        raise DatasetError(f"{what} {path}: not a fit config (no model section)")
    content = dict(content)
    content["data"] = group_settings(dict(content.get("data") or {}), f"{what} {path}")
    content["trainer"] = dict(content.get("trainer") or {})
    return content


def apply_overrides(config: dict[str, Any], overrides: Mapping[str, Any], shared_only: bool) -> dict[str, Any]:
    """``config`` with ``--SECTION.KEY VALUE`` overrides set (``data.source.root``, ``trainer.max_epochs``).

    Args:
        config: A fit config (data grouped).
        overrides: Dotted keys and their values.
        shared_only: Set only what the encoder's recipe shares (trainer keys, the data's source, synthetic
            and loader groups, the frames' size and colour), not the model or the rest of the data.

    Raises:
        DatasetError: For a key outside the trainer, model and data sections.
    """
    config = copy.deepcopy(config)
    data = flatten_settings(config["data"])
    for key, value in overrides.items():
        section, dot, rest = key.partition(".")
        if not dot or section not in ("trainer", "model", "data"):
            raise DatasetError(f"--{key}: overrides are --trainer.KEY, --model.KEY or --data.GROUP.KEY")
        if section == "data":
            flat = flatten_settings({rest: value})
            group = next((FLAT_KEYS[k][0] for k in flat if k in FLAT_KEYS), rest.partition(".")[0])
            if not shared_only or group in SHARED_GROUPS or set(flat) <= set(SHARED_FRAMES):
                data.update(flat)
        elif section == "trainer" or not shared_only:
            _set_dotted(config[section], rest, value)
    config["data"] = group_settings(data, strict=False)
    return config


def _set_dotted(mapping: dict[str, Any], key: str, value: Any) -> None:
    """``mapping[a][b][c] = value`` for the key ``a.b.c``, making the levels that are missing."""
    *parents, last = key.split(".")
    for name in parents:
        mapping = mapping.setdefault(name, {})
    mapping[last] = value


def encoder_recipe(config: Mapping[str, Any], encoder_config: str | None, source: str) -> dict[str, Any] | None:
    """The fit config of the recipe's stage-1 encoder, to retrain in every fold; None for a one-stage recipe.

    A zoo entry's encoder (``encoder_ckpt: zoo:NAME``) is retrained from the entry's own ``config.yaml``; any
    other encoder needs ``encoder_config``: a frozen encoder trained on some of the trials would leak them.

    Raises:
        DatasetError: For an encoder checkpoint whose recipe is not known.
    """
    encoder = flatten_settings(config["data"]).get("encoder_ckpt")
    if encoder_config is not None:
        return read_fit_config(encoder_config, "--encoder_config")
    if encoder is None:
        return None
    if str(encoder).startswith("zoo:"):
        path = zoo_dir() / str(encoder).removeprefix("zoo:") / "config.yaml"
        if not path.is_file():
            raise DatasetError(f"{source}: encoder_ckpt {encoder}: the zoo entry has no config.yaml to retrain it from")
        return read_fit_config(path, f"the config of encoder_ckpt {encoder}")
    raise DatasetError(
        f"{source}: encoder_ckpt {encoder} is a checkpoint; cross-validation retrains the encoder in every fold "
        "(a frozen one trained on some of the trials would leak them): give its fit config with --encoder_config"
    )
