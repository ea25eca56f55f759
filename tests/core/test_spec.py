"""Tests of the data contract, and that data/ stays apart from models and tasks (the layers: test_layers.py)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.layers import import_graph
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import Frames, Loader, Source, State, Windows

PACKAGE = Path(__file__).resolve().parents[2] / "dlfd_lightning"


def test_round_trip_through_plain_data() -> None:
    spec = DataSpec(
        views=("p2_left", "p1_left"),
        window=4,
        image_size=(32, 40),
        in_chans=1,
        state_fields=(("arm2_pose", 7), ("arm2_joints", 6), ("arm2_velocity", 7)),
        feature_dim=12,
        encoder_hash="ab" * 32,
    )
    plain = spec.to_dict()
    assert all(isinstance(v, (list, int, str)) for v in plain.values())
    assert DataSpec.from_dict(plain) == spec and DataSpec.coerce(plain) == spec and DataSpec.coerce(spec) is spec
    assert (spec.num_views, spec.state_dim, spec.serves_features) == (2, 20, True)
    assert DataSpec.coerce(None) == DataSpec()


def test_differences_name_each_field() -> None:
    a, b = DataSpec(), DataSpec(views=("p1_left", "p2_right"), window=5)
    assert a.differences(b) == [("views", ["p1_left", "p2_left"], ["p1_left", "p2_right"]), ("window", 1, 5)]
    assert a.differences(b, ignore=("views",)) == [("window", 1, 5)]
    assert a.differences(DataSpec()) == []


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"views": ()}, "views must be distinct"),
        ({"views": ("p1_left", "p1_left")}, "views must be distinct"),
        ({"window": 0}, "window must be >= 1"),
        ({"horizon": 0}, "horizon must be >= 1"),
        ({"image_size": (0, 4)}, "image_size"),
        ({"state_fields": (("arm2_pose", 0),)}, "state field"),
        ({"feature_dim": 8}, "go together"),
        ({"encoder_hash": "abc"}, "go together"),
    ],
)
def test_bad_specs_are_refused(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DataSpec(**kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no field"):
        DataSpec.from_dict({"views": ["p1_left"], "widnow": 3})


def test_the_datamodule_spec_describes_its_batches(tiny_root: Path, tmp_path: Path) -> None:
    dm = DLfDDataModule(
        source=Source(root=str(tiny_root), views=("p2_left", "p1_left")),
        windows=Windows(window=3),
        frames=Frames(image_size=(24, 32), grayscale=True),
        state=State(include_velocity=True),
        loader=Loader(batch_size=4, cache_dir=str(tmp_path), cache_workers=0),
    )
    spec = dm.spec
    assert spec.views == ("p2_left", "p1_left") and spec.in_chans == 1 and spec.feature_dim == 0
    assert [name for name, _ in spec.state_fields] == ["arm2_pose", "arm2_joints", "arm2_velocity"]
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    b = 4
    assert batch[K.IMAGES].shape == (b, spec.window, spec.num_views, spec.in_chans, *spec.image_size)
    assert batch[K.STATE].shape == (b, spec.window, spec.state_dim)
    assert batch[K.CALIBRATION].shape == (b, spec.num_views, spec.calibration_dim)
    assert batch[K.IMAGES].dtype == torch.uint8


def test_data_imports_no_model_or_task_code() -> None:
    # not even by name in a docstring: data/ describes data
    offenders = [
        f"{path.name}: {line.strip()}"
        for path in (PACKAGE / "data").rglob("*.py")
        for line in path.read_text().splitlines()
        if re.search(r"dlfd_lightning\.(models|tasks)", line)
    ]
    assert offenders == []
    graph = import_graph(PACKAGE)
    layers = (
        "dlfd_lightning.models",
        "dlfd_lightning.tasks",
        "dlfd_lightning.io.checkpoints",
        "dlfd_lightning.datamodules",
    )
    assert {
        (module, target)
        for module, targets in graph.items()
        if module == "dlfd_lightning.data" or module.startswith("dlfd_lightning.data.")
        for target in targets
        if target.startswith(layers)
    } == set()


def test_data_modules_load_without_torch() -> None:
    # a generator or cache process pays for what it uses: the package's lazy exports keep torch out
    modules = "dlfd_lightning.data.synthetic.dataset, dlfd_lightning.data.frames"
    code = f"import sys, {modules}; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
