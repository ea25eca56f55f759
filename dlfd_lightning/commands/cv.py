"""``cv``: a fit config cross-validated by trial, out-of-fold tables per step and per trial."""

from __future__ import annotations

from collections.abc import Sequence

from dlfd_lightning.core.cli_errors import CommandParser

__all__ = ["run"]


def run(args: Sequence[str]) -> None:
    """``cv``: train a recipe in every fold of a cross-validation by trial and report it out of fold."""
    from dlfd_lightning.apps.cv.options import CvOptions, cross_validate
    from dlfd_lightning.commands.overrides import parse_overrides

    parser = _parser()
    ns, rest = parser.parse_known_args(list(args))
    if ns.config is None and not ns.compare:
        parser.error("--config is required (or --compare DIR ...)")
    # --compare reads finished folders alone: its other arguments are not looked at
    cross_validate(CvOptions(**vars(ns)), {} if ns.compare else parse_overrides(parser, rest))


def _parser() -> CommandParser:
    """The parser of ``cv``'s options; the ``--SECTION.KEY VALUE`` overrides are left over."""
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
    _add_fold_options(parser)
    _add_run_options(parser)
    return parser


def _add_fold_options(parser: CommandParser) -> None:
    """The options that draw the folds: the scheme, their sizes, the trials, the seed, the validation trials."""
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


def _add_run_options(parser: CommandParser) -> None:
    """The options of what every fold runs (the images' ablation, the encoder, the folds alone) and where."""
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
