"""Per-frame CNN feature extractors: the backbones compared in Table 1 of the paper.

Every backbone maps normalised images ``(B, C, H, W)`` to feature vectors ``(B, num_features)`` and carries
an int attribute ``num_features``, the same contract timm models follow with ``num_classes=0``, so the
encoder can treat built-in and timm backbones alike. All of them accept any image size from 32x32 up and
grey input (``in_chans=1``).

Built-in names (:data:`BACKBONES`) and their feature vectors:

==========  ============  =================================================================================
name        num_features  what the feature vector is
==========  ============  =================================================================================
lenet       84            LeNet-5 F6 layer (after ReLU); adaptive pooling to 5x5 in front of the fc layers.
alexnet     256           torchvision AlexNet conv stack without its last max pool, global average pooled;
                          the fc layers (58.6M of its 61.1M parameters) are dropped.
vgg19       512           torchvision VGG19 conv stack (no BatchNorm), global average pooled; fc layers
                          dropped for the same reason.
resnet18    512           torchvision ResNet-18, global average pooled, ``fc`` removed.
googlenet   1024          torchvision GoogLeNet, global average pooled, no auxiliary heads, no dropout.
fcnn        C x h x w     :class:`FCNN`, the paper's feature CNN, pooled to a small grid, not globally.
==========  ============  =================================================================================

Any other name is passed to ``timm.create_model(name, pretrained=False, num_classes=0, ...)``.
Nothing is ever downloaded: trained weights come only from a local file
(:func:`dlfd_lightning.io.checkpoints.load_backbone_weights`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, cast

import torch
from torch import Tensor, nn
from torchvision.models import alexnet, googlenet, resnet18, vgg19

__all__ = ["BACKBONES", "FCNN", "LeNet", "build_backbone"]


def _positive_int(value: Any, name: str) -> int:
    """Return ``value`` if it is a positive int, else raise a ValueError naming the argument."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


class FCNN(nn.Module):
    """The paper's feature CNN (F-CNN).

    ``len(widths)`` blocks, each of ``convs_per_block`` times [3x3 conv, BatchNorm, ReLU] followed by a 2x2
    max pool; the default widths double from 64 to 512 as in the paper, and a CPU-sized variant is e.g.
    ``widths=(16, 32, 64, 128)``. The stack ends with adaptive average pooling to a small grid
    (``pool_size``) and a flatten, so ``num_features = widths[-1] * pool_size[0] * pool_size[1]``
    (3072 by default). Unlike global pooling this keeps where things are in the image, which the
    needle-insertion task needs to localise the target cross.

    Max pools use ``ceil_mode=True`` so odd sizes (61x78) keep their last row and column and small images
    never shrink to zero; the adaptive pool then makes the output size independent of the input size.

    Args:
        in_chans: Number of input channels (3 for RGB, 1 for grey).
        widths: Output channels of each block; the number of entries is the number of blocks.
        convs_per_block: Number of 3x3 convolutions in each block.
        pool_size: Output grid ``(height, width)`` of the final adaptive average pooling.
        batch_norm: Put a BatchNorm after every convolution (the convolutions then have no bias).
        spatial_softmax: End with a :class:`SpatialSoftmax` instead of the pooled grid: each channel of the
            last block becomes the expected image position (x, y) of its activation, so
            ``num_features = 2 * widths[-1]``. The keypoint pooling of deep visuomotor policies: where a
            thing is in the image becomes a number directly, which generalises from few demonstrations
            where a pooled grid tends to be memorised. The last block's max pool is then left out: the
            softmax reads the block's full-resolution map, twice as fine in each direction at no extra cost.
    """

    num_features: int

    def __init__(
        self,
        in_chans: int = 3,
        widths: Sequence[int] = (64, 128, 256, 512),
        convs_per_block: int = 2,
        pool_size: tuple[int, int] = (2, 3),
        *,
        batch_norm: bool = True,
        spatial_softmax: bool = False,
    ) -> None:
        super().__init__()
        _positive_int(in_chans, "in_chans")
        _positive_int(convs_per_block, "convs_per_block")
        widths = tuple(widths)
        if not widths:
            raise ValueError("widths must name at least one block width, got an empty sequence")
        for i, width in enumerate(widths):
            _positive_int(width, f"widths[{i}]")
        pool_size = tuple(pool_size)  # type: ignore[assignment]  # a YAML list arrives as list
        if len(pool_size) != 2:
            raise ValueError(f"pool_size must be (height, width), got {pool_size!r}")
        _positive_int(pool_size[0], "pool_size[0]")
        _positive_int(pool_size[1], "pool_size[1]")

        layers: list[nn.Module] = []
        channels = in_chans
        for index, width in enumerate(widths):
            for _ in range(convs_per_block):
                layers.append(nn.Conv2d(channels, width, kernel_size=3, padding=1, bias=not batch_norm))
                if batch_norm:
                    layers.append(nn.BatchNorm2d(width))
                layers.append(nn.ReLU(inplace=True))
                channels = width
            if not (spatial_softmax and index == len(widths) - 1):
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2, ceil_mode=True))
        self.features = nn.Sequential(*layers)
        self.pool: nn.Module
        if spatial_softmax:
            self.pool = SpatialSoftmax()
            self.num_features = 2 * widths[-1]
        else:
            self.pool = nn.AdaptiveAvgPool2d(pool_size)
            self.num_features = widths[-1] * pool_size[0] * pool_size[1]

        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                # He init keeps activation variance through deep ReLU stacks, also without BatchNorm.
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def forward(self, x: Tensor) -> Tensor:
        """Return the flattened feature grid.

        Args:
            x: Images ``(B, in_chans, H, W)``.

        Returns:
            Features ``(B, num_features)``, channel-major: ``(B, C, h, w)`` flattened.
        """
        x = self.features(x)  # (B, widths[-1], ceil(H / 2**n), ceil(W / 2**n)); n - 1 pools with spatial_softmax
        x = self.pool(x)  # (B, widths[-1], *pool_size) or (B, 2 * widths[-1])
        return torch.flatten(x, 1)  # (B, num_features)


class SpatialSoftmax(nn.Module):
    """Per-channel softmax over the image, then the expected (x, y) position: (B, C, H, W) -> (B, 2C).

    Positions run from -1 to 1 across the feature map; a learnt temperature sets how peaked the softmax is.
    """

    def __init__(self) -> None:
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) -> (B, 2C): expected x of every channel, then expected y of every channel."""
        b, c, h, w = x.shape
        attention = torch.softmax(x.flatten(2) / self.log_temperature.exp(), dim=-1).view(b, c, h, w)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)  # (W,)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)  # (H,)
        expected_x = (attention.sum(dim=2) * xs).sum(dim=-1)  # (B, C)
        expected_y = (attention.sum(dim=3) * ys).sum(dim=-1)  # (B, C)
        return torch.cat([expected_x, expected_y], dim=1)


class LeNet(nn.Module):
    """LeNet-5 shaped feature extractor.

    conv 5x5 (6) -> max pool -> conv 5x5 (16) -> max pool -> adaptive average pool to 5x5 -> fc 120 -> fc 84.
    The adaptive pool gives the fc layers the 16x5x5 input of the 32x32 original at any image size. ReLU and
    max pooling replace the original tanh and trainable subsampling, as in most modern re-implementations,
    because they train faster; the output is the 84-unit F6 layer after its ReLU.

    Args:
        in_chans: Number of input channels (3 for RGB, 1 for grey).
    """

    num_features: int = 84

    def __init__(self, in_chans: int = 3) -> None:
        super().__init__()
        _positive_int(in_chans, "in_chans")
        self.features = nn.Sequential(
            nn.Conv2d(in_chans, 6, kernel_size=5),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=2, stride=2),
            nn.Conv2d(6, 16, kernel_size=5),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=2, stride=2),
            nn.AdaptiveAvgPool2d((5, 5)),
        )
        self.fc = nn.Sequential(
            nn.Linear(16 * 5 * 5, 120),
            nn.ReLU(inplace=True),
            nn.Linear(120, self.num_features),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: Tensor) -> Tensor:
        """Return the F6 features.

        Args:
            x: Images ``(B, in_chans, H, W)`` with ``H, W >= 16``.

        Returns:
            Features ``(B, 84)``.
        """
        x = self.features(x)  # (B, 16, 5, 5)
        x = self.fc(torch.flatten(x, 1))  # (B, 84)
        return x


def _new_first_conv(conv: nn.Conv2d, in_chans: int, init: Callable[[Tensor], Any] | None) -> nn.Conv2d:
    """Return a conv of the same geometry as ``conv`` taking ``in_chans`` inputs.

    Args:
        conv: The model's original first convolution.
        in_chans: Number of input channels of the new convolution.
        init: The model's own weight initialiser, so the new layer starts like the one it replaces; None
            keeps PyTorch's default, which is what the model used.
    """
    new = nn.Conv2d(
        in_chans,
        conv.out_channels,
        kernel_size=conv.kernel_size,  # type: ignore[arg-type]
        stride=conv.stride,  # type: ignore[arg-type]
        padding=conv.padding,  # type: ignore[arg-type]
        dilation=conv.dilation,  # type: ignore[arg-type]
        groups=conv.groups,
        bias=conv.bias is not None,
        padding_mode=conv.padding_mode,
    )
    if init is not None:
        init(new.weight)
        if new.bias is not None:
            nn.init.zeros_(new.bias)
    return new


def _he_fan_out(weight: Tensor) -> Tensor:
    """Initialise as torchvision's ResNet and VGG do."""
    return nn.init.kaiming_normal_(weight, mode="fan_out", nonlinearity="relu")


def _googlenet_init(weight: Tensor) -> Tensor:
    """Initialise as torchvision's GoogLeNet does with ``init_weights=True``."""
    return nn.init.trunc_normal_(weight, mean=0.0, std=0.01, a=-2.0, b=2.0)


def _build_lenet(in_chans: int, **kwargs: Any) -> nn.Module:
    return LeNet(in_chans=in_chans, **kwargs)


def _build_fcnn(in_chans: int, **kwargs: Any) -> nn.Module:
    return FCNN(in_chans=in_chans, **kwargs)


def _build_alexnet(in_chans: int, **kwargs: Any) -> nn.Module:
    model = alexnet(weights=None, **kwargs)
    if in_chans != 3:
        model.features[0] = _new_first_conv(model.features[0], in_chans, init=None)
    # Dropping the last 3x3/2 max pool lets images down to 32x32 through (it needs a 3x3 map, which a
    # 61x78 image no longer has); global pooling then gives 256 features instead of 256x6x6 plus the
    # 4096-wide fc layers. Index 12 stays occupied so the conv keys match torchvision's checkpoints.
    model.features[12] = nn.Identity()
    model.avgpool = nn.AdaptiveAvgPool2d(1)
    model.classifier = nn.Identity()
    model.num_features = 256
    return cast(nn.Module, model)  # torchvision ships no type information


def _build_vgg19(in_chans: int, **kwargs: Any) -> nn.Module:
    model = vgg19(weights=None, **kwargs)
    if in_chans != 3:
        model.features[0] = _new_first_conv(model.features[0], in_chans, init=_he_fan_out)
    # Global pooling instead of the 7x7 grid and 4096-wide fc layers: 20M instead of 143M parameters.
    model.avgpool = nn.AdaptiveAvgPool2d(1)
    model.classifier = nn.Identity()
    model.num_features = 512
    return cast(nn.Module, model)


def _build_resnet18(in_chans: int, **kwargs: Any) -> nn.Module:
    model = resnet18(weights=None, **kwargs)
    if in_chans != 3:
        model.conv1 = _new_first_conv(model.conv1, in_chans, init=_he_fan_out)
    model.fc = nn.Identity()
    model.num_features = 512
    return cast(nn.Module, model)


def _build_googlenet(in_chans: int, **kwargs: Any) -> nn.Module:
    # transform_input re-normalises ImageNet-normalised RGB for Google's original weights; the images here
    # are normalised by the data pipeline and may be grey, so it stays off.
    options: dict[str, Any] = {"aux_logits": False, "init_weights": True, "transform_input": False}
    options.update(kwargs)
    if options["transform_input"] and in_chans != 3:
        raise ValueError(f"googlenet transform_input=True needs in_chans=3, got in_chans={in_chans}")
    model = googlenet(weights=None, **options)
    if in_chans != 3:
        model.conv1.conv = _new_first_conv(model.conv1.conv, in_chans, init=_googlenet_init)
    # The dropout belongs to the classifier; without it the features are deterministic in training too.
    model.dropout = nn.Identity()
    model.fc = nn.Identity()
    model.num_features = 1024
    return cast(nn.Module, model)


_BUILDERS: dict[str, Callable[..., nn.Module]] = {
    "lenet": _build_lenet,
    "alexnet": _build_alexnet,
    "vgg19": _build_vgg19,
    "resnet18": _build_resnet18,
    "googlenet": _build_googlenet,
    "fcnn": _build_fcnn,
}

#: Names of the built-in backbones; any other name is looked up in timm.
BACKBONES: tuple[str, ...] = tuple(_BUILDERS)


def build_backbone(name: str, in_chans: int = 3, **kwargs: Any) -> nn.Module:
    """Build a feature extractor by name, with fresh weights (never downloaded).

    Args:
        name: One of :data:`BACKBONES` (case-insensitive) or any timm model name (see
            ``timm.list_models()``); built-in names take precedence over timm's models of the same name.
        in_chans: Number of input channels (3 for RGB, 1 for grey). For torchvision models the first
            convolution is replaced by a freshly initialised one of the same geometry.
        **kwargs: Extra constructor arguments: :class:`FCNN` or :class:`LeNet` arguments for ``fcnn`` and
            ``lenet``, torchvision constructor arguments (e.g. ``zero_init_residual``) for the torchvision
            models, ``timm.create_model`` arguments (e.g. ``drop_path_rate``) for timm models.

    Returns:
        A module with an int attribute ``num_features`` whose forward maps ``(B, in_chans, H, W)`` to
        ``(B, num_features)``.

    Raises:
        ValueError: Unknown name or a ``pretrained`` argument.
    """
    _positive_int(in_chans, "in_chans")
    if "pretrained" in kwargs:
        raise ValueError(
            "build_backbone never downloads weights; drop pretrained= and load a local file with "
            "dlfd_lightning.io.checkpoints.load_backbone_weights (a state dict, Lightning checkpoint or .safetensors)"
        )
    builder = _BUILDERS.get(name.lower())
    if builder is not None:
        model = builder(in_chans, **kwargs)
    else:
        model = _build_timm(name, in_chans, **kwargs)
    return model


def _build_timm(name: str, in_chans: int, **kwargs: Any) -> nn.Module:
    import timm  # imported here: its import is slow and most runs use a built-in backbone

    if not timm.is_model(name):
        raise ValueError(
            f"unknown backbone {name!r}: use one of {', '.join(BACKBONES)} or a timm model name "
            f"(list them with timm.list_models(), e.g. timm.list_models('resnet*'))"
        )
    # num_classes=0 drops the classifier: forward returns the pre-logits features.
    model = timm.create_model(name, pretrained=False, num_classes=0, in_chans=in_chans, **kwargs)
    # timm's num_features is the width of forward_features; models with a conv head after pooling
    # (mobilenetv3, ghostnet, lcnet) or a widening pool (global_pool='catavgmax') return head_hidden_size
    # features instead, so that is the width the encoder must be told (reset_classifier is then unsupported).
    width = getattr(model, "head_hidden_size", None)
    if isinstance(width, int) and width != model.num_features:
        model.num_features = width  # type: ignore[assignment]  # torch types setattr for tensors/modules
    return model
