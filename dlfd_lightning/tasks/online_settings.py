"""A task's online rule kept as buffers, so its checkpoint and zoo entry carry what was chosen for it.

The rule (:class:`~dlfd_lightning.evaluation.online.OnlineRule`: the gate, the adaptation) is chosen on the
validation trials when ``fit`` ends (``online:`` in the fit config); every reader of the task then applies it
with no argument: ``fit``'s and ``test``'s shipped row, ``predict``, ``Policy``, ``export onnx``. A checkpoint
written before 0.12 has no such buffers: it loads with the rule ``none``, the model's poses as they are.
"""

from __future__ import annotations

from collections.abc import MutableMapping

import torch
from torch import Tensor, nn

from dlfd_lightning.evaluation.online import ONLINE_KINDS, OnlineRule
from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation
from dlfd_lightning.evaluation.online_band import OnlineBand
from dlfd_lightning.evaluation.online_gate import OnlineGate

PREFIX = "online_settings."
"""The buffers' prefix in a task's state dict."""


class OnlineSettings(nn.Module):
    """The rule's kind and per-step settings, as buffers (float64 and int64, saved with the weights).

    Args:
        horizon: steps H.
    """

    kind: Tensor
    gate_width: Tensor
    gate_warmup: Tensor
    forgetting: Tensor
    prior: Tensor
    offset: Tensor
    band_rate: Tensor
    band: Tensor

    def __init__(self, horizon: int = 1) -> None:
        super().__init__()
        self.register_buffer("kind", torch.tensor(0))  # the index in ONLINE_KINDS: 0, none
        self.register_buffer("gate_width", torch.zeros(horizon, dtype=torch.float64))
        self.register_buffer("gate_warmup", torch.zeros(horizon, dtype=torch.int64))
        self.register_buffer("forgetting", torch.ones(horizon, dtype=torch.float64))
        self.register_buffer("prior", torch.ones(horizon, dtype=torch.float64))
        self.register_buffer("offset", torch.tensor(False))
        self.register_buffer("band_rate", torch.zeros(horizon, dtype=torch.float64))
        self.register_buffer("band", torch.tensor(False))

    def rule(self) -> OnlineRule:
        """The rule these buffers hold."""
        kind = ONLINE_KINDS[int(self.kind)]
        gate = OnlineGate(tuple(self.gate_width.tolist()), tuple(int(v) for v in self.gate_warmup.tolist()))
        adaptation = OnlineAdaptation(tuple(self.forgetting.tolist()), tuple(self.prior.tolist()), bool(self.offset))
        band = OnlineBand(tuple(self.band_rate.tolist())) if bool(self.band) else None
        return OnlineRule(kind, gate if "gate" in kind else None, adaptation if "adapt" in kind else None, band)

    def store(self, rule: OnlineRule) -> None:
        """Keep ``rule`` (of this horizon) in the buffers."""
        if rule.horizon not in (None, len(self.forgetting)):
            raise ValueError(f"the online rule has {rule.horizon} steps; the task predicts {len(self.forgetting)}")
        self.kind.fill_(ONLINE_KINDS.index(rule.kind))
        if rule.gate is not None:
            self.gate_width.copy_(torch.tensor(rule.gate.width, dtype=torch.float64))
            self.gate_warmup.copy_(torch.tensor(rule.gate.warmup, dtype=torch.int64))
        if rule.adaptation is not None:
            self.forgetting.copy_(torch.tensor(rule.adaptation.forgetting, dtype=torch.float64))
            self.prior.copy_(torch.tensor(rule.adaptation.prior, dtype=torch.float64))
            self.offset.fill_(rule.adaptation.offset)
        self.band.fill_(rule.band is not None)
        if rule.band is not None:
            self.band_rate.copy_(torch.tensor(rule.band.rate, dtype=torch.float64))


def fill_missing(state: MutableMapping[str, Tensor], task: nn.Module) -> None:
    """Give a state dict written before the rule existed the task's own (``none``) buffers, so it loads strictly."""
    for name, value in task.state_dict().items():
        if name.startswith(PREFIX) or f".{PREFIX}" in name:
            state.setdefault(name, value.clone())
