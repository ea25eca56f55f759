"""The block-diagonal layout of the filter's ``P``: which weights each covariance block holds.

A layout is a list of :class:`BlockSet`; the functions here move between the flat weight order (every
parameter of every group, flattened row-major) and the blocks: the columns of a block, a flat Jacobian cut
into blocks, and per-block weight changes gathered back into the flat vector.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from dlfd_lightning.optim.settings import EKFMode, EKFSettings


@dataclass(frozen=True)
class BlockSet:
    """Blocks of equal size whose covariances are stored together, ``(num_blocks, block_size, block_size)``.

    Attributes:
        owner: Index into the flat parameter list of the parameter whose state holds the covariance.
        num_blocks: How many blocks the set has.
        block_size: Weights per block.
        segments: ``(start, length)`` column ranges of the flat weight vector; each range is split evenly over
            the blocks (block ``i`` takes the ``i``-th ``length // num_blocks`` columns of every range).
    """

    owner: int
    num_blocks: int
    block_size: int
    segments: tuple[tuple[int, int], ...]


def check_groups(param_groups: Sequence[dict[str, Any]]) -> None:
    """Refuse a parameter group that overrides a filter-wide setting (they share one innovation covariance)."""
    first = param_groups[0]
    for i, group in enumerate(param_groups):
        for key in EKFSettings.names():
            if group[key] != first[key]:
                raise ValueError(
                    f"ExtendedKalmanFilter: param group {i} sets {key}={group[key]!r} but group 0 has "
                    f"{first[key]!r}; the filter has one setting for all groups, pass it to the optimizer "
                    "instead of a group"
                )


def build_layout(param_groups: Sequence[dict[str, Any]], mode: EKFMode) -> list[BlockSet]:
    """Lay out the covariance blocks of the groups' parameters for a mode (see :mod:`dlfd_lightning.optim.ekf`).

    Raises:
        ValueError: In ``"neuron"`` mode, for a group whose tensors do not share a leading size.
    """
    sizes = [p.numel() for g in param_groups for p in g["params"]]
    offsets = [0, *list(_cumsum(sizes))]
    if mode == "global":
        return [BlockSet(0, 1, offsets[-1], ((0, offsets[-1]),))]
    layout: list[BlockSet] = []
    index = 0
    for g, group in enumerate(param_groups):
        members = list(range(index, index + len(group["params"])))
        index += len(members)
        if not members:
            continue
        if mode == "group":
            start, stop = offsets[members[0]], offsets[members[-1] + 1]
            layout.append(BlockSet(members[0], 1, stop - start, ((start, stop - start),)))
        elif mode == "layer":
            layout.extend(BlockSet(j, 1, sizes[j], ((offsets[j], sizes[j]),)) for j in members)
        else:
            layout.append(_neuron_blocks(g, group["params"], members, sizes, offsets))
    return layout


def _neuron_blocks(
    g: int, params: Sequence[Tensor], members: list[int], sizes: list[int], offsets: list[int]
) -> BlockSet:
    """The node-decoupled blocks of group ``g``: block ``i`` holds slice ``i`` of every tensor of the group."""
    shapes = [tuple(p.shape) for p in params]
    leading = {s[0] if s else None for s in shapes}
    if len(leading) != 1 or None in leading:
        raise ValueError(
            f"ExtendedKalmanFilter(mode='neuron'): param group {g} has tensors of shapes {shapes}; "
            "every tensor of a group must have the same leading size (one slice per neuron). Pass "
            "one group per layer, e.g. RecurrentMLP.layer_param_groups()"
        )
    neurons = shapes[0][0]
    return BlockSet(
        members[0],
        neurons,
        sum(sizes[j] // neurons for j in members),
        tuple((offsets[j], sizes[j]) for j in members),
    )


def block_columns(bs: BlockSet) -> Tensor:
    """Flat weight indices of every block of a set, ``(num_blocks, block_size)``."""
    parts = [torch.arange(s, s + n).reshape(bs.num_blocks, -1) for s, n in bs.segments]
    return torch.cat(parts, dim=1)


def block_jacobians(layout: Sequence[BlockSet], jac: Tensor) -> list[Tensor]:
    """Split a flat ``(M, n)`` Jacobian into per-set ``(num_blocks, k, M)`` tensors (views where possible)."""
    rows = jac.shape[0]
    out = []
    for bs in layout:
        parts = [jac[:, s : s + n].reshape(rows, bs.num_blocks, -1) for s, n in bs.segments]
        cat = parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)  # (M, nb, k)
        out.append(cat.permute(1, 2, 0))  # (nb, k, M)
    return out


def scatter(layout: Sequence[BlockSet], deltas: list[Tensor], num_weights: int) -> Tensor:
    """Gather per-set weight changes ``(num_blocks, k)`` into the flat ``(n,)`` vector."""
    flat = deltas[0].new_empty(num_weights)
    for bs, delta in zip(layout, deltas, strict=True):
        widths = [n // bs.num_blocks for _, n in bs.segments]
        for (s, n), part in zip(bs.segments, delta.split_with_sizes(widths, dim=-1), strict=True):
            flat[s : s + n] = part.reshape(-1)  # (nb, width) row-major = the tensor's row-major slices
    return flat


def _cumsum(values: Sequence[int]) -> Iterable[int]:
    """Running sums of ``values``."""
    total = 0
    for v in values:
        total += v
        yield total
