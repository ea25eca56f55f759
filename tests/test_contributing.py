"""The task that CONTRIBUTING.md shows as the way to add one runs as written."""

from __future__ import annotations

import re
import textwrap
from collections.abc import Sequence

import torch
from helpers import REPO
from lightning.pytorch.cli import OptimizerCallable
from torch import Tensor

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec, SpecLike
from dlfd_lightning.models.heads import DenseHead
from dlfd_lightning.tasks.base import PoseTask, adam


def test_the_documented_task_builds_trains_and_keeps_its_spec() -> None:
    text = (REPO / "CONTRIBUTING.md").read_text()
    block = re.search(r"\n( {6}class StateOnlyTask.*?)\n\n- ", text, re.S)
    assert block is not None, "CONTRIBUTING.md no longer shows StateOnlyTask"
    names = {
        "PoseTask": PoseTask,
        "adam": adam,
        "DenseHead": DenseHead,
        "K": K,
        "Sequence": Sequence,
        "OptimizerCallable": OptimizerCallable,
        "SpecLike": SpecLike,
        "Tensor": Tensor,
    }
    exec(textwrap.dedent(block.group(1)), names)
    fields = (("arm2_pose", 7), ("arm2_joints", 6), ("arm2_velocity", 7))
    spec = DataSpec(window=3, state_fields=fields, horizon=2)
    task = names["StateOnlyTask"](spec=spec)
    batch = {K.STATE: torch.randn(5, 3, 20), K.PAD_MASK: torch.zeros(5, 3, dtype=torch.bool)}
    out = task(batch)
    assert out.shape == (5, 2, 7) and not out.any()  # it starts at its baseline
    optimizer = task.configure_optimizers()
    (out - 1).square().mean().backward()
    optimizer.step()
    assert task(batch).any()  # and learns from there
    assert task.hparams["spec"] == spec.to_dict()
