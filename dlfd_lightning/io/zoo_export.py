"""``zoo export``: a task checkpoint written as a zoo entry's weights, ``check.json`` and ``entry.json``."""

from __future__ import annotations

import json
from pathlib import Path

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.io.checkpoints import load_task
from dlfd_lightning.io.format import class_path_of
from dlfd_lightning.io.zoo import CHECK_FILE, check_output, save_entry
from dlfd_lightning.io.zoo_entry import ENTRY_FILE, Weights, read_entry_file, starting_entry, write_entry_file


def export_entry(checkpoint: str | Path, folder: str | Path) -> list[str]:
    """Write ``checkpoint``'s task into ``folder`` as a zoo entry; the lines that say what was written.

    A folder without ``entry.json`` gets a starting one: the facts the task knows (sha256, task class, views,
    shapes, online rule) filled in, the data, figures and card left for the author. A folder with one keeps
    everything of it but the two facts new weights change: ``sha256`` and ``online``.

    Raises:
        CheckpointError: For a checkpoint that is no task's, or an ``entry.json`` there that is not JSON.
    """
    task = load_task(str(checkpoint))
    path, digest = save_entry(task, folder)
    reference = path.with_name(CHECK_FILE)
    reference.write_text(json.dumps({"poses": check_output(task.eval())}, indent=1) + "\n")
    entry = path.with_name(ENTRY_FILE)
    online = task.online_rule().describe()
    if entry.is_file():
        try:
            data = json.loads(entry.read_text())
        except ValueError as err:
            raise CheckpointError(f"{entry}: not JSON ({err}); fix or delete it, then export again") from err
        data.update(sha256=digest, online=online)  # the rest is the author's
        said = f"updated {entry} (its digest and online rule; the rest as it was)"
    else:
        spec = task.spec
        weights = Weights(
            name=path.parent.name, sha256=digest, task_class=class_path_of(task), views=tuple(spec.views),
            window=spec.window, image_size=tuple(spec.image_size), horizon=spec.horizon,
            data="TODO: the data and split", online=online,
        )  # fmt: skip
        command = f"python -m dlfd_lightning zoo export {checkpoint} {folder}"
        data = starting_entry(weights, path.stat().st_size, command)
        said = f"wrote {entry}: fill in its data, figures and card (a model of features: its encoder entry)"
    write_entry_file(entry, data)
    read_entry_file(entry)  # what it wrote reads back as an entry
    return [f"wrote {path} and {reference}", said, f"sha256 {digest}"]
