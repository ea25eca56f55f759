"""Tests of the self-recurrent MLP and its per-sample Jacobians."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from dlfd_lightning.models.jacobian import batched_jacobian, jacobian_loop
from dlfd_lightning.models.rmlp import RecurrentMLP
from dlfd_lightning.optim.ekf import EKFMeasurement, ExtendedKalmanFilter


def window_batch(
    batch: int, window: int, features: int, dtype: torch.dtype = torch.float32, seed: int = 0
) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, window, features, generator=g, dtype=dtype)
    mask = torch.zeros(batch, window, dtype=torch.bool)
    mask[0, :2] = True  # a window reaching two steps before its trial's start
    mask[1, :1] = True
    return x, mask


def test_default_shapes_and_parameter_count() -> None:
    model = RecurrentMLP()
    assert model(torch.randn(3, 4, 80)).shape == (3, 7)
    # 80 -> 20: W, b, u; 20 -> 7: W, b
    assert sum(p.numel() for p in model.parameters()) == 80 * 20 + 20 + 20 + 20 * 7 + 7
    deep = RecurrentMLP(in_features=6, hidden_sizes=(5, 4), out_features=3, activation="sigmoid")
    assert deep(torch.randn(2, 3, 6)).shape == (2, 3)
    assert [len(g["params"]) for g in deep.layer_param_groups()] == [3, 3, 2]


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="hidden_sizes"):
        RecurrentMLP(hidden_sizes=())
    with pytest.raises(ValueError, match="activation"):
        RecurrentMLP(activation="gelu")  # type: ignore[arg-type]
    model = RecurrentMLP()
    with pytest.raises(ValueError, match=r"\(B, N, 80\)"):
        model(torch.randn(3, 4, 81))
    with pytest.raises(ValueError, match="pad_mask"):
        model(torch.randn(3, 4, 80), torch.zeros(3, 4))


def test_padded_steps_are_skipped() -> None:
    torch.manual_seed(0)
    model = RecurrentMLP(in_features=5, hidden_sizes=(6, 4), out_features=3).double()
    x = torch.randn(2, 6, 5, dtype=torch.float64)
    mask = torch.zeros(2, 6, dtype=torch.bool)
    mask[:, :2] = True
    x_padded = x.clone()
    x_padded[:, :2] = float("nan")  # whatever sits in padded steps must not matter
    torch.testing.assert_close(model(x_padded, mask), model(x[:, 2:]), rtol=1e-14, atol=1e-14)
    _, jac = batched_jacobian(model, x_padded, mask)
    assert torch.isfinite(jac).all()
    # A fully padded window never leaves the zero state: the output is the output layer's bias.
    all_pad = torch.ones(2, 6, dtype=torch.bool)
    torch.testing.assert_close(model(x, all_pad), model.output.bias.detach().expand(2, 3))


def test_jacobian_equals_central_finite_differences() -> None:
    torch.manual_seed(0)
    model = RecurrentMLP(in_features=3, hidden_sizes=(4, 3), out_features=2).double()
    x, mask = window_batch(3, 4, 3, dtype=torch.float64)
    outputs, jac = batched_jacobian(model, x, mask)  # (B, m), (B, m, n)
    with torch.no_grad():
        torch.testing.assert_close(outputs, model(x, mask), rtol=0, atol=1e-15)
        eps = 1e-6
        columns = []
        for p in model.parameters():
            flat = p.view(-1)
            for i in range(flat.numel()):
                keep = flat[i].item()
                flat[i] = keep + eps
                up = model(x, mask)
                flat[i] = keep - eps
                down = model(x, mask)
                flat[i] = keep
                columns.append((up - down) / (2 * eps))  # (B, m)
    fd = torch.stack(columns, dim=-1)  # (B, m, n)
    assert jac.shape == fd.shape == (3, 2, 46)
    torch.testing.assert_close(jac, fd, rtol=1e-6, atol=1e-8)
    _, loop = jacobian_loop(model, x, mask)
    torch.testing.assert_close(jac, loop, rtol=1e-12, atol=1e-14)


def test_vmapped_jacobian_equals_loop_on_default_model() -> None:
    torch.manual_seed(0)
    model = RecurrentMLP()
    x, mask = window_batch(6, 4, 80)
    out_fast, fast = batched_jacobian(model, x, mask)
    out_loop, loop = jacobian_loop(model, x, mask)
    torch.testing.assert_close(out_fast, out_loop)
    torch.testing.assert_close(fast, loop, rtol=1e-5, atol=1e-6)
    _, no_mask = batched_jacobian(model, x, None)
    assert no_mask.shape == (6, 7, 1787)


def test_jacobian_follows_params_order_and_subset() -> None:
    torch.manual_seed(0)
    model = RecurrentMLP(in_features=3, hidden_sizes=(4,), out_features=2)
    x, mask = window_batch(2, 4, 3)
    _, full = batched_jacobian(model, x, mask)
    params = list(model.parameters())
    sizes = [p.numel() for p in params]
    parts = full.split(sizes, dim=-1)
    _, reordered = batched_jacobian(model, x, mask, params=params[::-1])
    torch.testing.assert_close(reordered, torch.cat(parts[::-1], dim=-1))
    _, subset = batched_jacobian(model, x, mask, params=[params[1]])
    torch.testing.assert_close(subset, parts[1])
    with pytest.raises(ValueError, match="not a parameter"):
        batched_jacobian(model, x, mask, params=[torch.nn.Parameter(torch.zeros(2))])


def test_jacobian_under_no_grad_inference_mode_and_chunked() -> None:
    """Lightning runs validation and prediction under inference mode; confidence bands need H there too."""
    torch.manual_seed(0)
    model = RecurrentMLP(in_features=3, hidden_sizes=(4,), out_features=2)
    x, mask = window_batch(2, 4, 3)
    _, reference = batched_jacobian(model, x, mask)
    with torch.no_grad():
        _, no_grad = batched_jacobian(model, x, mask)
    with torch.inference_mode():
        inference_x = x.clone()  # an inference tensor, as a batch created in predict_step would be
        _, inference = batched_jacobian(model, inference_x, mask)
    _, chunked = batched_jacobian(model, x, mask, chunk_size=1)
    for jac in (no_grad, inference, chunked):
        torch.testing.assert_close(jac, reference, rtol=0, atol=0)


def teacher_data(n: int, seed: int) -> tuple[Tensor, Tensor]:
    torch.manual_seed(100)
    teacher = RecurrentMLP(in_features=3, hidden_sizes=(6,), out_features=2)
    with torch.no_grad():
        teacher.hidden[0].recurrent_weight.fill_(0.8)  # a target that depends on past steps
        teacher.hidden[0].linear.weight.mul_(3.0)
        g = torch.Generator().manual_seed(seed)
        x = torch.randn(n, 6, 3, generator=g)
        return x, teacher(x)


@pytest.mark.parametrize("mode", ["global", "neuron"])
def test_ekf_training_learns_a_sequence_task(mode: str) -> None:
    x_train, y_train = teacher_data(400, seed=1)
    x_test, y_test = teacher_data(200, seed=2)
    torch.manual_seed(0)
    model = RecurrentMLP(in_features=3, hidden_sizes=(10,), out_features=2)
    groups = model.layer_param_groups() if mode == "neuron" else model.parameters()
    opt = ExtendedKalmanFilter(groups, anneal_steps=100, mode=mode)  # type: ignore[arg-type]

    def test_mse() -> float:
        with torch.no_grad():
            return float((model(x_test) - y_test).square().mean())

    initial = test_mse()
    mean_predictor = float((y_test - y_train.mean(0)).square().mean())
    for i in range(0, 400, 8):
        x, y = x_train[i : i + 8], y_train[i : i + 8]

        def closure(x: Tensor = x, y: Tensor = y) -> EKFMeasurement:
            y_hat, jac = batched_jacobian(model, x, params=opt.params)
            return EKFMeasurement(y - y_hat, jac)

        assert not opt.step(closure).skipped
    final = test_mse()
    # One pass over 400 windows; measured: 0.34 at start, 0.30 for the mean predictor, final 0.005 (global)
    # and 0.010 (neuron).
    assert final < 0.1 * initial
    assert final < 0.06 * mean_predictor


@pytest.mark.parametrize("activation", ["tanh", "sigmoid", "relu"])
def test_the_written_out_jacobian_equals_torch_func_in_the_filters_column_order(activation: str) -> None:
    """weight_jacobian (the band's, traceable into an ONNX graph) is batched_jacobian over layer_param_groups,
    on two hidden layers and windows with padded starts of every length."""
    torch.manual_seed(0)
    model = RecurrentMLP(6, (4, 3), 5, activation).double()
    x = torch.randn(5, 4, 6, dtype=torch.float64)
    pad = torch.arange(4)[None] < torch.arange(5)[:, None]  # row k: its first k steps padded (the last: all)
    params = [p for group in model.layer_param_groups() for p in group["params"]]
    _, reference = batched_jacobian(model, x, pad, params=params)  # (5, 5, n)
    outputs, jacobian = model.weight_jacobian(x, pad)
    assert jacobian.shape == reference.shape == (5, 5, sum(p.numel() for p in params))
    torch.testing.assert_close(jacobian, reference, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(outputs, model(x, pad), rtol=0, atol=0)  # the forward pass's outputs, bit for bit
    torch.testing.assert_close(model.weight_jacobian(x)[1], batched_jacobian(model, x, None, params=params)[1])
