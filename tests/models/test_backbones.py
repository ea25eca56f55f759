from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import torch
import torchvision
from torch import nn

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.io.weights import load_backbone_weights
from dlfd_lightning.models.backbones import BACKBONES, FCNN, LeNet, build_backbone

# The big torchvision nets are slow on CPU: batch 1 at the smallest size they accept (32x32) and a
# non-divisible one; the others at the image sizes used here (64x80) and a non-divisible one (61x78).
SIZES = {
    "vgg19": (1, [(32, 32), (33, 41)]),
    "googlenet": (1, [(32, 32), (33, 41)]),
    "alexnet": (1, [(32, 32), (33, 41)]),
}
DEFAULT_SIZES = (2, [(64, 80), (61, 78)])
EXPECTED_FEATURES = {
    "lenet": 84,
    "alexnet": 256,
    "vgg19": 512,
    "resnet18": 512,
    "googlenet": 1024,
    "fcnn": 3072,
}
SMALL_FCNN = {"widths": (8, 16), "convs_per_block": 1, "pool_size": (2, 2)}


def test_backbones_lists_the_builtins() -> None:
    assert set(BACKBONES) == set(EXPECTED_FEATURES)


@pytest.mark.parametrize("in_chans", [3, 1])
@pytest.mark.parametrize("name", BACKBONES)
def test_builtin_output_shape(name: str, in_chans: int) -> None:
    torch.manual_seed(0)
    model = build_backbone(name, in_chans=in_chans).eval()
    assert isinstance(model.num_features, int)
    assert model.num_features == EXPECTED_FEATURES[name]
    batch, sizes = SIZES.get(name, DEFAULT_SIZES)
    with torch.no_grad():
        for height, width in sizes:
            out = model(torch.randn(batch, in_chans, height, width))
            assert out.shape == (batch, model.num_features), (height, width)
            assert torch.isfinite(out).all()


@pytest.mark.parametrize("name", ["lenet", "googlenet", "fcnn"])
def test_train_mode_returns_features_that_backpropagate(name: str) -> None:
    # googlenet returns a namedtuple in training mode when it has auxiliary heads; it must not here.
    model = build_backbone(name, in_chans=1).train()
    out = model(torch.randn(2, 1, 32, 32))
    assert isinstance(out, torch.Tensor)
    assert out.shape == (2, model.num_features)
    (out * torch.randn_like(out)).sum().backward()  # a random direction: no symmetry cancels the gradient
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None for g in grads)
    first, last = grads[0], grads[-1]
    assert first is not None and last is not None
    assert float(first.abs().sum()) > 0 and float(last.abs().sum()) > 0  # from the input end to the output end


def test_builtin_names_are_case_insensitive() -> None:
    assert isinstance(build_backbone("LeNet"), LeNet)


@pytest.mark.parametrize(("name", "expected"), [("resnet10t", 512), ("mobilenetv3_small_050", 1024)])
def test_timm_backbone(name: str, expected: int) -> None:
    # mobilenetv3 has a conv head after pooling: its output (1024) is wider than timm's num_features (288).
    model = build_backbone(name, in_chans=1).eval()
    assert model.num_features == expected
    with torch.no_grad():
        out = model(torch.randn(2, 1, 61, 78))
    assert out.shape == (2, model.num_features)


def test_timm_widening_pool_sets_num_features() -> None:
    model = build_backbone("resnet10t", global_pool="catavgmax").eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, 32, 32))
    assert model.num_features == 1024
    assert out.shape == (1, 1024)


@pytest.mark.parametrize(
    ("widths", "convs_per_block", "pool_size", "expected"),
    [
        ((64, 128, 256, 512), 2, (2, 3), 512 * 2 * 3),
        ((16, 32, 64, 128), 2, (2, 3), 128 * 2 * 3),
        ((8, 16, 32), 3, (3, 4), 32 * 3 * 4),
        ((16,), 1, (1, 1), 16),
    ],
)
def test_fcnn_configuration(
    widths: tuple[int, ...], convs_per_block: int, pool_size: tuple[int, int], expected: int
) -> None:
    model = FCNN(in_chans=1, widths=widths, convs_per_block=convs_per_block, pool_size=pool_size).eval()
    assert model.num_features == expected
    convs = [m for m in model.modules() if isinstance(m, nn.Conv2d)]
    assert len(convs) == len(widths) * convs_per_block
    assert [c.out_channels for c in convs[::convs_per_block]] == list(widths)
    with torch.no_grad():
        assert model(torch.randn(2, 1, 61, 78)).shape == (2, expected)


def test_fcnn_without_batch_norm() -> None:
    model = FCNN(widths=(8, 16), batch_norm=False)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    assert all(m.bias is not None for m in model.modules() if isinstance(m, nn.Conv2d))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"widths": ()},
        {"widths": (16, 0)},
        {"convs_per_block": 0},
        {"pool_size": (2,)},
        {"pool_size": (2, 0)},
        {"in_chans": 0},
    ],
)
def test_fcnn_rejects_bad_arguments(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        FCNN(**kwargs)  # type: ignore[arg-type]


def _blob_image(column: int, noise: float, generator: torch.Generator) -> torch.Tensor:
    image = noise * torch.randn(1, 3, 64, 80, generator=generator)
    image[:, :, 26:38, column : column + 12] += 3.0
    return image


def _layout_ratio(model: nn.Module) -> float:
    """Feature distance between blobs at left and right over that between two noisy left blobs."""
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        left_a = model(_blob_image(8, 0.1, generator))
        left_b = model(_blob_image(8, 0.1, generator))
        right = model(_blob_image(60, 0.1, generator))
    return float((left_a - right).norm() / (left_a - left_b).norm())


def test_fcnn_keeps_spatial_layout() -> None:
    torch.manual_seed(0)
    grid = FCNN(widths=(8, 16, 32), pool_size=(2, 3)).eval()
    assert _layout_ratio(grid) > 5.0
    # The same network pooled globally is nearly blind to where the blob is: the grid is what keeps it.
    torch.manual_seed(0)
    pooled = FCNN(widths=(8, 16, 32), pool_size=(1, 1)).eval()
    assert _layout_ratio(grid) > 2 * _layout_ratio(pooled)


def build_with_weights(name: str, path: Path | str, **kwargs: Any) -> nn.Module:
    model = build_backbone(name, **kwargs)
    load_backbone_weights(model, path)
    return model


def _assert_same_outputs(a: nn.Module, b: nn.Module, in_chans: int = 3) -> None:
    x = torch.randn(2, in_chans, 40, 48)
    with torch.no_grad():
        torch.testing.assert_close(a.eval()(x), b.eval()(x), rtol=0, atol=0)


def _trained_small_fcnn() -> FCNN:
    torch.manual_seed(0)
    model = FCNN(in_chans=1, **SMALL_FCNN)  # type: ignore[arg-type]
    # Non-trivial BatchNorm statistics, so a round trip that dropped buffers would show.
    model.train()(torch.randn(4, 1, 40, 48))
    return model


def test_weights_round_trip_plain_state_dict(tmp_path: Path) -> None:
    source = _trained_small_fcnn()
    path = tmp_path / "fcnn.pt"
    torch.save(source.state_dict(), path)
    loaded = build_with_weights("fcnn", path, in_chans=1, **SMALL_FCNN)
    _assert_same_outputs(source, loaded, in_chans=1)


def test_weights_lightning_checkpoint_with_prefix(tmp_path: Path) -> None:
    source = _trained_small_fcnn()
    state = {f"model.backbone.{key}": value for key, value in source.state_dict().items()}
    path = tmp_path / "epoch=3.ckpt"
    torch.save({"state_dict": state, "epoch": 3, "hyper_parameters": {"lr": 1e-3}}, path)
    loaded = build_with_weights("fcnn", str(path), in_chans=1, **SMALL_FCNN)
    _assert_same_outputs(source, loaded, in_chans=1)


def test_weights_safetensors(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    source = _trained_small_fcnn()
    path = tmp_path / "fcnn.safetensors"
    save_file({f"module.{key}": value for key, value in source.state_dict().items()}, str(path))
    loaded = build_with_weights("fcnn", path, in_chans=1, **SMALL_FCNN)
    _assert_same_outputs(source, loaded, in_chans=1)


def test_weights_torchvision_classification_checkpoint(tmp_path: Path) -> None:
    # A torchvision ImageNet-style state dict still has its fc layer: it must be ignored, not reported.
    torch.manual_seed(0)
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    loaded = build_with_weights("resnet18", path)
    reference.fc = nn.Identity()
    _assert_same_outputs(reference, loaded)


def test_weights_timm_classification_checkpoint(tmp_path: Path) -> None:
    import timm

    reference = timm.create_model("resnet10t", pretrained=False, num_classes=10)
    path = tmp_path / "resnet10t.pth"
    torch.save(reference.state_dict(), path)
    loaded = build_with_weights("resnet10t", path)
    reference.fc = nn.Identity()  # what num_classes=0 gives a timm ResNet
    _assert_same_outputs(reference, loaded)


def test_weights_shape_mismatch_names_parameter_and_shapes(tmp_path: Path) -> None:
    path = tmp_path / "fcnn.pt"
    torch.save(FCNN(in_chans=3, **SMALL_FCNN).state_dict(), path)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"fcnn\.pt.*'features\.0\.weight'.*\(8, 3, 3, 3\).*\(8, 1, 3, 3\)"):
        build_with_weights("fcnn", path, in_chans=1, **SMALL_FCNN)


def test_weights_missing_and_unexpected_keys(tmp_path: Path) -> None:
    state = _trained_small_fcnn().state_dict()
    del state["features.1.running_mean"]
    path = tmp_path / "partial.pt"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"partial\.pt.*missing parameters 'features\.1\.running_mean'"):
        build_with_weights("fcnn", path, in_chans=1, **SMALL_FCNN)
    state = {**_trained_small_fcnn().state_dict(), "decoder.weight": torch.zeros(1)}
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"unexpected parameters 'decoder\.weight'"):
        build_with_weights("fcnn", path, in_chans=1, **SMALL_FCNN)


def test_weights_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.pt"
    with pytest.raises(CheckpointError, match=r"nowhere\.pt"):
        build_with_weights("lenet", path)


class _Pickled:
    pass


def test_weights_refuses_arbitrary_pickles(tmp_path: Path) -> None:
    path = tmp_path / "unsafe.ckpt"
    torch.save({"state_dict": LeNet().state_dict(), "extra": _Pickled()}, path)
    with pytest.raises(ValueError, match=r"unsafe\.ckpt.*weights_only"):
        build_with_weights("lenet", path)


def test_weights_file_without_state_dict(tmp_path: Path) -> None:
    path = tmp_path / "list.pt"
    torch.save([torch.zeros(1)], path)
    with pytest.raises(ValueError, match=r"list\.pt holds no state dict"):
        build_with_weights("lenet", path)


def test_unknown_name() -> None:
    with pytest.raises(ValueError, match=r"no_such_net.*fcnn.*timm\.list_models"):
        build_backbone("no_such_net")


def test_pretrained_is_refused() -> None:
    with pytest.raises(ValueError, match="never downloads"):
        build_backbone("resnet10t", pretrained=True)


def test_googlenet_transform_input_needs_rgb() -> None:
    with pytest.raises(ValueError, match="transform_input"):
        build_backbone("googlenet", in_chans=1, transform_input=True)


def test_lenet_parameter_count_is_classic() -> None:
    # conv1 + conv2 + fc 400->120 + fc 120->84: LeNet-5 on 32x32 grey, without its 10-way output layer.
    assert sum(math.prod(p.shape) for p in LeNet(in_chans=1).parameters()) == 156 + 2416 + 48120 + 10164


def test_spatial_softmax_returns_where_the_activation_is() -> None:
    from dlfd_lightning.models.backbones import SpatialSoftmax

    pool = SpatialSoftmax()
    x = torch.full((1, 2, 5, 9), -50.0)
    x[0, 0, 0, 8] = 50.0  # channel 0 peaks top-right
    x[0, 1, 4, 0] = 50.0  # channel 1 peaks bottom-left
    out = pool(x)
    assert out.shape == (1, 4)
    torch.testing.assert_close(out[0], torch.tensor([1.0, -1.0, -1.0, 1.0]), atol=1e-4, rtol=0)
    fcnn = build_backbone("fcnn", widths=(8, 16), spatial_softmax=True)
    assert fcnn.num_features == 32 and fcnn(torch.randn(2, 3, 40, 50)).shape == (2, 32)
    # the softmax reads the last block before its pool: one pool for two blocks, a 20x25 map of 40x50 input
    assert sum(isinstance(m, torch.nn.MaxPool2d) for m in fcnn.modules()) == 1
    assert fcnn.features(torch.randn(1, 3, 40, 50)).shape == (1, 16, 20, 25)
