"""The extended Kalman filter's contract beyond its algebra: defaults, argument and shape errors, the block layout
of every mode against a dense textbook decoupled filter, where its state lives, and what loading keeps.

These pin what the mutation run of ``dlfd_lightning/optim/ekf.py`` showed no test pinned (see CONTRIBUTING.md).
"""

from __future__ import annotations

import re

import pytest
import torch
from torch import Tensor, nn

from dlfd_lightning.models.jacobian import batched_jacobian
from dlfd_lightning.optim.ekf import EKFMeasurement, ExtendedKalmanFilter


def two_layer(seed: int = 0) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)).double()


def batch(seed: int = 1) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(5, 3, generator=g, dtype=torch.float64)
    return x, torch.sin(x[:, :2]) + 0.5


def measure(model: nn.Module, opt: ExtendedKalmanFilter, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    y_hat, jac = batched_jacobian(model, x, params=opt.params)  # (B, m), (B, m, n)
    return y - y_hat, jac


def flat(model: nn.Module) -> Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def exact(message: str) -> str:
    return "^" + re.escape(message) + "$"


# ---------------------------------------------------------------------------------------------------------------
# Defaults and argument errors


def test_defaults_are_the_documented_literature_values() -> None:
    opt = ExtendedKalmanFilter(two_layer().parameters())
    assert opt.defaults == {
        "p0": 100.0,
        "r": 1.0,
        "r_min": 0.01,
        "q": 1e-2,
        "q_min": 1e-6,
        "anneal_steps": 10_000,
        "mode": "global",
    }


def test_boundary_arguments_are_accepted() -> None:
    params = list(two_layer().parameters())
    ExtendedKalmanFilter(params, p0=0.5)  # any positive p0, not only p0 > 1
    ExtendedKalmanFilter(params, q=0.0, q_min=0.0)  # Q = 0 is allowed, R = 0 is not
    ExtendedKalmanFilter(params, anneal_steps=0)  # the floors from the first step


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"r": 0.0}, "ExtendedKalmanFilter: r must be > 0, got 0.0"),
        ({"q": -1.0}, "ExtendedKalmanFilter: q must be >= 0, got -1.0"),
        (
            {"r_min": 0.0},
            "ExtendedKalmanFilter: r_min=0 cannot be reached by exponential annealing from r=1.0; use a small "
            "positive floor such as 0.0001, or r_min=1.0",
        ),
        ({"anneal_steps": -1}, "ExtendedKalmanFilter: anneal_steps must be >= 0, got -1"),
        (
            {"mode": "diagonal"},
            "ExtendedKalmanFilter: mode must be one of ('global', 'group', 'layer', 'neuron'), got 'diagonal'",
        ),
    ],
)
def test_bad_arguments_name_the_argument_and_the_bound(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=exact(message)):
        ExtendedKalmanFilter(two_layer().parameters(), **kwargs)  # type: ignore[arg-type]


def test_group_overriding_a_filter_setting_is_refused_with_the_fix() -> None:
    model = two_layer()
    groups: list[dict[str, object]] = [
        {"params": model[0].parameters()},
        {"params": model[2].parameters(), "r": 5.0},
    ]
    message = (
        "ExtendedKalmanFilter: param group 1 sets r=5.0 but group 0 has 1.0; the filter has one setting for all "
        "groups, pass it to the optimizer instead of a group"
    )
    with pytest.raises(ValueError, match=exact(message)):
        ExtendedKalmanFilter(groups)


@pytest.mark.parametrize("second", ["bias", "scalar"])
def test_neuron_mode_refuses_tensors_without_a_shared_leading_size(second: str) -> None:
    weight = nn.Parameter(torch.zeros(4, 3))
    other = nn.Parameter(torch.zeros(2)) if second == "bias" else nn.Parameter(torch.zeros(()))
    shapes = [(4, 3), (2,)] if second == "bias" else [(4, 3), ()]
    message = (
        f"ExtendedKalmanFilter(mode='neuron'): param group 0 has tensors of shapes {shapes}; every tensor of a "
        "group must have the same leading size (one slice per neuron). Pass one group per layer, e.g. "
        "RecurrentMLP.layer_param_groups()"
    )
    with pytest.raises(ValueError, match=exact(message)):
        ExtendedKalmanFilter([{"params": [weight, other]}], mode="neuron")


# ---------------------------------------------------------------------------------------------------------------
# Parameter groups added later


def test_group_added_before_the_first_step_gets_its_own_block() -> None:
    model = two_layer()
    opt = ExtendedKalmanFilter(model[0].parameters(), mode="group", q=0.0, q_min=0.0)
    opt.add_param_group({"params": model[2].parameters()})
    assert opt.num_weights == sum(p.numel() for p in model.parameters())
    x, y = batch()
    opt.step(lambda: EKFMeasurement(*measure(model, opt, x, y)))
    dense = opt.dense_covariance()
    first = sum(p.numel() for p in model[0].parameters())
    assert torch.count_nonzero(dense[:first, first:]) == 0  # the new group is uncorrelated with the first
    assert torch.count_nonzero(dense[first:, first:] - torch.diag(dense[first:, first:].diagonal())) > 0


def test_group_added_after_the_first_step_is_refused() -> None:
    model = two_layer()
    opt = ExtendedKalmanFilter(model[0].parameters())
    x, y = batch()
    # the second layer is not in the filter; its output still depends on the first layer's weights
    opt.step(lambda: EKFMeasurement(*measure(model, opt, x, y)))
    message = (
        "ExtendedKalmanFilter: cannot add a parameter group after the first step; the covariance blocks are "
        "already built. Create the optimizer with all groups."
    )
    with pytest.raises(ValueError, match=exact(message)):
        opt.add_param_group({"params": model[2].parameters()})


# ---------------------------------------------------------------------------------------------------------------
# Block layouts against a dense textbook decoupled filter


def dense_dekf_step(
    weights: Tensor, cov: Tensor, blocks: list[Tensor], xi: Tensor, g: Tensor, r: float
) -> tuple[Tensor, Tensor]:
    """One decoupled EKF update written densely: ``S = R + sum_i G_i P_i G_i^T``, ``K_i = P_i G_i^T S^-1``,
    ``w_i += K_i xi``, ``P_i -= K_i G_i P_i``; ``blocks`` lists each block's flat weight indices."""
    s = r * torch.eye(xi.numel(), dtype=torch.float64)
    for idx in blocks:
        s += g[:, idx] @ cov[idx][:, idx] @ g[:, idx].T
    s_inv = torch.linalg.inv(s)
    weights, cov = weights.clone(), cov.clone()
    for idx in blocks:
        p_i = cov[idx][:, idx]
        k_i = p_i @ g[:, idx].T @ s_inv  # (k, M)
        weights[idx] += k_i @ xi
        cov[idx[:, None], idx[None, :]] = p_i - k_i @ g[:, idx] @ p_i
    return weights, cov


def layered(model: nn.Sequential) -> list[dict[str, object]]:
    """Three groups (first layer's weight, an empty group, then the rest) to exercise offsets and gaps."""
    first, last = model[0], model[2]
    return [
        {"params": [first.weight]},
        {"params": []},
        {"params": [first.bias]},
        {"params": [last.weight, last.bias]},
    ]


def neuron_groups(model: nn.Sequential) -> list[dict[str, object]]:
    return [{"params": [model[0].weight, model[0].bias]}, {"params": [model[2].weight, model[2].bias]}]


def block_indices(mode: str) -> list[Tensor]:
    """Flat weight indices of each block for ``two_layer`` grouped as the test groups it (W1 12, b1 4, W2 8, b2 2)."""
    ar = torch.arange
    if mode == "group":  # groups [W1], [], [b1], [W2, b2]
        return [ar(0, 12), ar(12, 16), ar(16, 26)]
    if mode == "layer":
        return [ar(0, 12), ar(12, 16), ar(16, 24), ar(24, 26)]
    # neuron: row i of W1 with b1[i]; row j of W2 with b2[j]
    return [torch.cat([ar(3 * i, 3 * i + 3), torch.tensor([12 + i])]) for i in range(4)] + [
        torch.cat([ar(16 + 4 * j, 16 + 4 * j + 4), torch.tensor([24 + j])]) for j in range(2)
    ]


@pytest.mark.parametrize("mode", ["group", "layer", "neuron"])
def test_every_mode_equals_the_dense_decoupled_filter_over_its_blocks(mode: str) -> None:
    model = two_layer()
    groups = neuron_groups(model) if mode == "neuron" else layered(model)
    p0, r = 3.0, 0.5
    opt = ExtendedKalmanFilter(groups, p0=p0, r=r, r_min=r, q=0.0, q_min=0.0, mode=mode)  # type: ignore[arg-type]
    blocks = block_indices(mode)
    weights, cov = flat(model), p0 * torch.eye(26, dtype=torch.float64)
    for seed in (1, 2):
        x, y = batch(seed)
        xi, jac = measure(model, opt, x, y)
        weights, cov = dense_dekf_step(weights, cov, blocks, xi.reshape(-1), jac.reshape(-1, 26), r)
        measurement = EKFMeasurement(xi, jac)
        result = opt.step(lambda measurement=measurement: measurement)  # type: ignore[misc]
        torch.testing.assert_close(flat(model), weights, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(opt.dense_covariance(), cov, rtol=1e-9, atol=1e-12)
        # the step's trace is that of the whole block-diagonal P (blocks (nb, k, k) with nb != k included)
        torch.testing.assert_close(result.trace_p, cov.trace(), rtol=1e-12, atol=0)


def test_each_block_set_lives_on_its_first_parameter() -> None:
    model = two_layer()
    opt = ExtendedKalmanFilter(layered(model), mode="group")
    opt.dense_covariance()  # builds P0
    shapes = {
        name: tuple(opt.state[p]["covariance"].shape)
        for name, p in model.named_parameters()
        if "covariance" in opt.state[p]
    }
    assert shapes == {"0.weight": (1, 12, 12), "0.bias": (1, 4, 4), "2.weight": (1, 10, 10)}


def test_state_is_complete_before_the_first_update() -> None:
    opt = ExtendedKalmanFilter(two_layer().parameters(), q=0.02, q_min=0.001, r=2.0, r_min=0.1)
    opt.dense_covariance()
    state = opt.state_dict()["state"][0]
    assert {k: v for k, v in state.items() if k != "covariance"} == {"step": 0, "skipped": 0, "q": 0.02, "r": 2.0}


# ---------------------------------------------------------------------------------------------------------------
# Loading


def stepped(mode: str = "neuron") -> tuple[nn.Sequential, ExtendedKalmanFilter]:
    model = two_layer()
    opt = ExtendedKalmanFilter(neuron_groups(model), mode=mode)  # type: ignore[arg-type]
    x, y = batch()
    opt.step(lambda: EKFMeasurement(*measure(model, opt, x, y)))
    return model, opt


def test_loaded_covariance_is_float64_and_not_shared_with_the_saved_dict() -> None:
    model, opt = stepped()
    saved = opt.state_dict()
    saved["state"] = {k: dict(v) for k, v in saved["state"].items()}
    saved["state"][0]["covariance"] = saved["state"][0]["covariance"].float()  # e.g. written by a cast
    kept = {k: v["covariance"].clone() for k, v in saved["state"].items() if "covariance" in v}
    fresh = ExtendedKalmanFilter(neuron_groups(model), mode="neuron")
    fresh.load_state_dict(saved)
    assert all(c.dtype == torch.float64 for c in fresh._covariances())
    x, y = batch(2)
    fresh.step(lambda: EKFMeasurement(*measure(model, fresh, x, y)))
    for k, cov in kept.items():  # updating the loaded filter must not write into the caller's state dict
        assert torch.equal(saved["state"][k]["covariance"], cov)


def test_load_refuses_a_wrong_covariance_on_any_block_set() -> None:
    model, opt = stepped()
    saved = opt.state_dict()
    last_owner = 2  # the second layer's weight: owner of the second set, after a bias that has no covariance
    saved["state"][last_owner]["covariance"] = saved["state"][last_owner]["covariance"][:1]
    message = (
        "ExtendedKalmanFilter.load_state_dict: parameter 2 has a saved covariance of shape (1, 5, 5), but "
        "mode='neuron' on these parameters needs (2, 5, 5); load a checkpoint of the same model and mode"
    )
    with pytest.raises(ValueError, match=exact(message)):
        ExtendedKalmanFilter(neuron_groups(model), mode="neuron").load_state_dict(saved)


def test_load_refuses_a_covariance_on_a_parameter_that_owns_no_block() -> None:
    model, opt = stepped()
    saved = opt.state_dict()
    saved["state"][1] = {"covariance": torch.eye(4, dtype=torch.float64)[None]}  # the first bias owns nothing
    with pytest.raises(ValueError, match=re.escape("parameter 1 has a saved covariance of shape (1, 4, 4)")):
        ExtendedKalmanFilter(neuron_groups(model), mode="neuron").load_state_dict(saved)


# ---------------------------------------------------------------------------------------------------------------
# Jacobian shapes


def test_transposed_flat_jacobian_is_refused() -> None:
    model = two_layer()
    opt = ExtendedKalmanFilter(model.parameters())
    xi, jac = measure(model, opt, *batch())
    transposed = jac.reshape(10, 26).T  # (n, M): the right numel, the wrong orientation
    message = (
        "ExtendedKalmanFilter: the closure's jacobian has shape (26, 10); expected (10, 26) (innovation entries x "
        "weights) or (B, m, 26) with B * m = 10"
    )
    with pytest.raises(ValueError, match=exact(message)):
        opt.step(lambda: EKFMeasurement(xi, transposed))


def per_parameter(jac: Tensor, opt: ExtendedKalmanFilter) -> list[Tensor]:
    parts = jac.split([p.numel() for p in opt.params], dim=-1)  # [(B, m, numel)]
    return [part.reshape(*jac.shape[:-1], *p.shape) for part, p in zip(parts, opt.params, strict=True)]


def test_per_parameter_jacobian_errors_name_the_tensor() -> None:
    model = two_layer()
    opt = ExtendedKalmanFilter(model.parameters())
    xi, jac = measure(model, opt, *batch())
    parts = per_parameter(jac, opt)
    short = (
        "ExtendedKalmanFilter: the closure's jacobian is a list of 3 tensors; expected one per parameter (4), in "
        "optimizer.params order"
    )
    with pytest.raises(ValueError, match=exact(short)):
        opt.step(lambda: EKFMeasurement(xi, parts[:3]))
    swapped = [parts[0].transpose(-1, -2), *parts[1:]]  # W1's (4, 3) slice given as (3, 4): same numel
    message = (
        "ExtendedKalmanFilter: jacobian[0] has shape (5, 2, 3, 4); expected (10, *(4, 3)) for parameter 0 of "
        "shape (4, 3)"
    )
    with pytest.raises(ValueError, match=exact(message)):
        opt.step(lambda: EKFMeasurement(xi, swapped))


def test_predictive_variance_of_a_per_parameter_jacobian_equals_the_flat_one() -> None:
    model, opt = stepped()
    _, jac = measure(model, opt, *batch(3))
    expected = opt.predictive_variance(jac.reshape(10, 26))  # (M,)
    got = opt.predictive_variance(per_parameter(jac, opt))
    assert got.shape == (10,)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=0)
