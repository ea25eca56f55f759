"""``cv``: a fit config cross-validated by trial, out-of-fold tables per step and per trial."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dlfd_lightning.core.cli_errors import CommandParser
from dlfd_lightning.core.errors import DatasetError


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


def run(args: Sequence[str]) -> None:
    """``cv``: train a recipe in every fold of a cross-validation by trial and report it out of fold."""
    from dlfd_lightning.apps.cv.config import (
        CrossValidation,
        apply_overrides,
        default_val_trials,
        encoder_recipe,
        forward_folds,
        read_fit_config,
    )
    from dlfd_lightning.apps.cv.run import run_cv
    from dlfd_lightning.commands.overrides import parse_overrides
    from dlfd_lightning.datamodules.settings import configured_source, flatten_settings

    parser = CommandParser(
        prog="python -m dlfd_lightning cv",
        description=(
            "Cross-validate a fit config by trial: the trials in --folds outer folds; in each, the recipe (and the "
            "encoder it reads, retrained there) trains on the other trials, a few of them validating, and predicts "
            "the held-out ones. Writes cv.md, cv.csv and PNGs: the out-of-fold error per horizon step beside the "
            "baselines, the change against last_command with its paired bootstrap interval over trials, the worst "
            "trial, the share of trials won, the band's coverage. Finished runs are kept; a killed one resumes."
        ),
        epilog="Any key of the config can be replaced: --data.source.root ROOT, --trainer.max_epochs 5, "
        "--model.init_args.members 3 (trainer and data.source/synthetic/loader keys apply to the encoder too).",
    )
    parser.add_argument("--config", help="a fit config, e.g. configs/dlfd/best_history_ensemble.yaml")
    parser.add_argument(
        "--compare",
        nargs="+",
        metavar="DIR",
        help="print finished cross-validations side by side (variants of a recipe) and stop",
    )
    parser.add_argument(
        "--scheme",
        choices=("shuffled", "forward"),
        default="shuffled",
        help="shuffled: seeded folds, each trained on every other trial; forward: blocks of consecutive trials, "
        "each trained on the trials recorded before it alone, its latest ones validating (default shuffled)",
    )
    parser.add_argument("--folds", type=int, default=5, help="outer folds of the shuffled scheme (default 5)")
    parser.add_argument(
        "--block", type=int, default=10, help="trials per forward fold, and per row of the drift table (default 10)"
    )
    parser.add_argument(
        "--first", type=int, default=20, help="trials before the forward scheme's first test block (default 20)"
    )
    parser.add_argument(
        "--trials", default=None, help="trials the folds partition: 1-50, 1-10,12 or [1, 2] (default: the config's)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the folds' draw (default 0)")
    parser.add_argument(
        "--val_trials",
        type=int,
        default=None,
        help="validation trials drawn from each fold's training trials (default: as many as the config lists, "
        "else its val_fraction of a fold's training trials)",
    )
    parser.add_argument("--blank", action="store_true", help="also train on blanked images: what the images add")
    parser.add_argument(
        "--encoder_config",
        default=None,
        help="the fit config of the encoder to retrain in every fold (default: its zoo entry's config.yaml)",
    )
    parser.add_argument(
        "--encoders_from",
        default=None,
        help="an earlier cv folder of the same folds: read each fold's encoder from it instead of training one",
    )
    parser.add_argument(
        "--only_folds",
        default=None,
        help="run and report these folds alone, 0-based: '[0]' (a costly setting on some folds; default: all)",
    )
    parser.add_argument("--out", default=None, help="output folder (default outputs/cv/<config name>)")
    ns, rest = parser.parse_known_args(list(args))
    if ns.compare:
        from dlfd_lightning.apps.cv.compare import compare

        print(compare([Path(d) for d in ns.compare]))
        return
    if ns.config is None:
        parser.error("--config is required (or --compare DIR ...)")
    overrides = parse_overrides(parser, rest)
    config = apply_overrides(read_fit_config(ns.config, "--config"), overrides, shared_only=False)
    encoder = encoder_recipe(config, ns.encoder_config, f"--config {ns.config}")
    if encoder is not None:
        encoder = apply_overrides(encoder, overrides, shared_only=True)
    data = flatten_settings(config["data"])
    listed = [data.get(k) for k in ("train_trials", "val_trials", "test_trials")]
    if ns.trials is not None:
        trials = parse_trials(ns.trials)
    elif all(isinstance(v, list) for v in listed):
        trials = sorted({int(t) for part in listed for t in (part or [])})
    else:
        trials = list(data.get("trials") or configured_source(config["data"]).trials())
    folds = len(forward_folds(trials, ns.block, ns.first)) if ns.scheme == "forward" else ns.folds
    val_trials = ns.val_trials if ns.val_trials is not None else default_val_trials(data, len(trials), folds)
    cv = CrossValidation(
        config=config,
        encoder=encoder,
        trials=tuple(trials),
        folds=folds,
        seed=ns.seed,
        val_trials=val_trials,
        blank=ns.blank,
        out=Path(ns.out or f"outputs/cv/{Path(ns.config).stem}" + ("-forward" if ns.scheme == "forward" else "")),
        source=Path(ns.config).name,
        encoders_from=Path(ns.encoders_from) if ns.encoders_from else None,
        only=tuple(parse_trials(ns.only_folds)) if ns.only_folds is not None else None,
        scheme=ns.scheme,
        block=ns.block,
        first=ns.first,
    )
    run_cv(cv)
