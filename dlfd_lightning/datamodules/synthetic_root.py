"""The synthetic data a config asks for (``synthetic.trials``): written on first use to the quickstart's root alone.

Only the default root (``data/synthetic``) is written: a mistyped ``--data.source.root`` with the quickstart's
config is an error that names it, not 95 MB of trials in a new folder. A root that already exists is used as
it is, with a note where it holds other trials or another generator's data than the config would write.
"""

from __future__ import annotations

import logging
from pathlib import Path

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.dlfd.reader import available_trials
from dlfd_lightning.datamodules.settings import Source, Synthetic

__all__ = ["DEFAULT_SYNTHETIC_ROOT", "note_existing_root", "write_on_first_use"]

log = logging.getLogger(__name__)

DEFAULT_SYNTHETIC_ROOT = Source.root
"""The quickstart's root (``data/synthetic``, relative to the working folder): the only one written on first use."""


def write_on_first_use(root: Path, synthetic: Synthetic, workers: int) -> None:
    """Write ``synthetic``'s trials to the missing ``root`` if it is the default root.

    Raises:
        DatasetError: For any other missing root, naming it and the ``synth`` command that would make it.
    """
    n = synthetic.trials
    if root.resolve() != Path(DEFAULT_SYNTHETIC_ROOT).resolve():
        raise DatasetError(
            f"dataset root {str(root)!r} does not exist. Synthetic data is written on first use only to the "
            f"default root {DEFAULT_SYNTHETIC_ROOT}; to make {n} synthetic trials there run "
            f"`python -m dlfd_lightning synth --out {root} --trials {n}`"
        )
    from dlfd_lightning.data.synthetic.dataset import write_synthetic_dataset

    log.info("writing %d synthetic trials to %s (first use)", n, root)
    write_synthetic_dataset(
        root,
        trials=n,
        seed=synthetic.seed,
        samples=synthetic.samples,
        workers=workers,
        camera_offset=synthetic.camera_offset,
    )


def note_existing_root(root: Path, trials: int) -> None:
    """Warn where an existing d-lfd ``root`` holds another number of trials or another generator's data."""
    found = len(available_trials(root)) if (root / "Data").is_dir() else 0
    if found != trials:
        log.warning(
            "%s already holds %d trials; synthetic.trials=%d applies only when the root does not exist (delete "
            "it to write the configured dataset)",
            root,
            found,
            trials,
        )
    _warn_if_old_generator(root)


def _warn_if_old_generator(root: Path) -> None:
    """A synthetic root written by another generator version holds other motion than its seed now gives."""
    from dlfd_lightning.data.synthetic.dataset import GENERATOR_FILE, GENERATOR_VERSION, generator_version

    version = generator_version(root)
    if version is None:
        log.warning(
            "%s has no %s: if it is synthetic data written by 0.8 or earlier, its motion is not what the "
            "configured seed now gives (0.9 made the set-point's tremor white); delete the folder to write "
            "the current data",
            root,
            GENERATOR_FILE,
        )
    elif version != GENERATOR_VERSION:
        log.warning(
            "%s was written by synthetic generator %d, this package's is %d: delete the folder to write the "
            "data the configured seed now gives",
            root,
            version,
            GENERATOR_VERSION,
        )
