"""Tests of the extended Kalman filter optimiser: exactness on linear models, decoupling, numerics, state."""

from __future__ import annotations

import io
from collections.abc import Callable

import pytest
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, TensorDataset

from dlfd_lightning.models.jacobian import batched_jacobian
from dlfd_lightning.models.rmlp import RecurrentMLP
from dlfd_lightning.optim.ekf import EKFMeasurement, EKFStepResult, ExtendedKalmanFilter

FIXED = {"q": 0.0, "q_min": 0.0}  # Q = 0 and, with r_min = r, a fixed R: the linear filter is exact


def closure_for(
    model: nn.Module, opt: ExtendedKalmanFilter, *inputs: Tensor | None, target: Tensor
) -> Callable[[], EKFMeasurement]:
    def closure() -> EKFMeasurement:
        y_hat, jac = batched_jacobian(model, *inputs, params=opt.params)  # (B, m), (B, m, n)
        return EKFMeasurement(target - y_hat, jac, loss=(target - y_hat).square().mean())

    return closure


def flat_weights(model: nn.Module) -> Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def linear_data(bias: bool, n: int = 40, f: int = 3, m: int = 2) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, f, generator=g, dtype=torch.float64)
    w_true = torch.randn(m, f, generator=g, dtype=torch.float64)
    y = x @ w_true.T + 0.1 * torch.randn(n, m, generator=g, dtype=torch.float64)
    if bias:
        y = y + torch.tensor([0.5, -1.0], dtype=torch.float64)
    return x, y


def zero_linear(f: int, m: int, bias: bool) -> nn.Linear:
    model = nn.Linear(f, m, bias=bias).double()
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()  # w0 = 0, the prior mean of Bayesian linear regression
    return model


@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("mode", ["global", "neuron"])
def test_linear_model_equals_bayesian_linear_regression(bias: bool, mode: str) -> None:
    p0, r = 10.0, 0.5
    x, y = linear_data(bias)
    n, f = x.shape
    m = y.shape[1]
    model = zero_linear(f, m, bias)
    # One group [W, b]: in neuron mode block k is (W[k], b[k]); on a linear model outputs are independent
    # a posteriori, so the node-decoupled filter is exact too.
    opt = ExtendedKalmanFilter(model.parameters(), p0=p0, r=r, r_min=r, mode=mode, **FIXED)  # type: ignore[arg-type]
    for i in range(0, n, 5):
        result = opt.step(closure_for(model, opt, x[i : i + 5], target=y[i : i + 5]))
        assert not result.skipped

    xa = torch.cat([x, torch.ones(n, 1, dtype=torch.float64)], dim=1) if bias else x  # (n, F')
    fa = xa.shape[1]
    cov = torch.linalg.inv(xa.T @ xa / r + torch.eye(fa, dtype=torch.float64) / p0)  # (F', F')
    mean = cov @ xa.T @ y / r  # (F', m)

    torch.testing.assert_close(model.weight.detach(), mean[:f].T, rtol=1e-8, atol=1e-12)
    if bias:
        torch.testing.assert_close(model.bias.detach(), mean[f], rtol=1e-8, atol=1e-12)
    expected = torch.zeros(m * fa, m * fa, dtype=torch.float64)
    for k in range(m):
        idx = torch.tensor([k * f + j for j in range(f)] + ([m * f + k] if bias else []))
        expected[idx[:, None], idx[None, :]] = cov
    got = opt.dense_covariance()
    torch.testing.assert_close(got, expected, rtol=1e-8, atol=1e-8 * float(cov.abs().max()))


def test_minibatch_update_equals_sequential_updates() -> None:
    x, y = linear_data(bias=True, n=6)
    models, opts = [], []
    for _ in range(2):
        model = zero_linear(3, 2, bias=True)
        models.append(model)
        opts.append(ExtendedKalmanFilter(model.parameters(), p0=5.0, r=0.3, r_min=0.3, **FIXED))
    opts[0].step(closure_for(models[0], opts[0], x, target=y))  # one update with M = 6 * 2
    for i in range(6):
        opts[1].step(closure_for(models[1], opts[1], x[i : i + 1], target=y[i : i + 1]))
    torch.testing.assert_close(flat_weights(models[0]), flat_weights(models[1]), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(opts[0].dense_covariance(), opts[1].dense_covariance(), rtol=1e-10, atol=1e-12)


def rmlp_batches(
    steps: int, batch: int = 4, window: int = 4, features: int = 5, outputs: int = 2, seed: int = 0
) -> list[tuple[Tensor, Tensor, Tensor]]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(steps):
        x = torch.randn(batch, window, features, generator=g)
        mask = torch.zeros(batch, window, dtype=torch.bool)
        mask[0, :1] = True
        y = torch.stack([x[:, -1, 0] * x[:, -2, 1], torch.tanh(x[:, :, 2].sum(1))], dim=1)[:, :outputs]
        out.append((x, mask, y))
    return out


def small_rmlp(seed: int = 0, dtype: torch.dtype = torch.float32) -> RecurrentMLP:
    torch.manual_seed(seed)
    return RecurrentMLP(in_features=5, hidden_sizes=(8,), out_features=2).to(dtype)


def test_one_step_matches_textbook_equations_on_default_rmlp() -> None:
    """Default RMLP (1787 weights): exercises the striped downdate of blocks wider than 512."""
    torch.manual_seed(0)
    model = RecurrentMLP().double()
    x = torch.randn(2, 4, 80, dtype=torch.float64)
    y = torch.randn(2, 7, dtype=torch.float64)
    opt = ExtendedKalmanFilter(model.parameters(), p0=100.0, r=0.5, r_min=0.1, q=1e-2, q_min=1e-6)
    # Start from a non-diagonal P so the reference sees a general covariance.
    n = opt.num_weights
    a = torch.randn(n, 20, dtype=torch.float64)
    p_start = 100.0 * torch.eye(n, dtype=torch.float64) + a @ a.T
    opt._covariances()[0][0].copy_(p_start)
    w_start = flat_weights(model)
    y_hat, jac = batched_jacobian(model, x)
    h = jac.reshape(-1, n).T  # (n, M): the textbook H
    xi = (y - y_hat).reshape(-1)
    a_inv = torch.linalg.inv(0.5 * torch.eye(14, dtype=torch.float64) + h.T @ p_start @ h)
    gain = p_start @ h @ a_inv
    w_expected = w_start + gain @ xi
    p_expected = p_start - gain @ h.T @ p_start + 1e-2 * torch.eye(n, dtype=torch.float64)

    result = opt.step(closure_for(model, opt, x, target=y))
    assert not result.skipped and result.q == 1e-2 and result.r == 0.5
    torch.testing.assert_close(result.nis, xi @ a_inv @ xi, rtol=1e-10, atol=0)
    torch.testing.assert_close(flat_weights(model), w_expected, rtol=1e-9, atol=1e-10)
    p = opt.dense_covariance()
    torch.testing.assert_close(p, p_expected, rtol=1e-9, atol=1e-9)
    assert (p - p.T).abs().max() <= 1e-15 * p.abs().max()


def test_large_block_rounding_asymmetry_is_erased_within_a_stripe_cycle() -> None:
    """Blocks over 512 weights are downdated by one GEMM; one stripe per step is mirrored back."""
    torch.manual_seed(0)
    model = RecurrentMLP()  # 1787 weights: 4 stripes of 512 rows
    opt = ExtendedKalmanFilter(model.parameters())
    x, y = torch.randn(5, 1, 4, 80), torch.randn(5, 1, 7)
    opt.step(closure_for(model, opt, x[0], target=y[0]))
    cov = opt._covariances()[0][0]  # (n, n)
    scale = float(cov.abs().max())
    cov.add_(1e-12 * scale * torch.randn_like(cov).tril(-1))  # as a BLAS rounding triangles unlike could
    for i in range(1, 4):
        opt.step(closure_for(model, opt, x[i], target=y[i]))  # stripes 1, 2, 3
    assert float((cov - cov.T).abs().max()) > 1e-14 * scale  # stripe 0 still carries it
    opt.step(closure_for(model, opt, x[4], target=y[4]))  # stripe 0: a full cycle since the damage
    assert float((cov - cov.T).abs().max()) <= 1e-15 * float(cov.abs().max())  # exact on MKL


def test_single_block_decoupled_equals_global() -> None:
    batches = rmlp_batches(5)
    runs = {}
    for mode in ("global", "group"):
        model = small_rmlp(dtype=torch.float64)
        opt = ExtendedKalmanFilter(model.parameters(), mode=mode)  # one group: one block
        for x, mask, y in batches:
            opt.step(closure_for(model, opt, x.double(), mask, target=y.double()))
        runs[mode] = (flat_weights(model), opt.dense_covariance())
    torch.testing.assert_close(runs["group"][0], runs["global"][0], rtol=1e-12, atol=0)
    torch.testing.assert_close(runs["group"][1], runs["global"][1], rtol=1e-12, atol=0)

    # A model with a single parameter tensor: one block per tensor is the global filter.
    single = {}
    for mode in ("global", "layer"):
        torch.manual_seed(1)
        net = nn.Sequential(nn.Linear(3, 4, bias=False), nn.Tanh()).double()
        opt = ExtendedKalmanFilter(net.parameters(), mode=mode)
        for x, _, y in batches:
            opt.step(closure_for(net, opt, x[:, -1, :3].double(), target=y.double().repeat(1, 2)))
        single[mode] = (flat_weights(net), opt.dense_covariance())
    torch.testing.assert_close(single["layer"][0], single["global"][0], rtol=1e-12, atol=0)
    torch.testing.assert_close(single["layer"][1], single["global"][1], rtol=1e-12, atol=0)


@pytest.mark.parametrize("mode", ["layer", "neuron"])
def test_decoupled_modes_keep_blocks_uncorrelated(mode: str) -> None:
    model = small_rmlp(dtype=torch.float64)
    groups = model.layer_param_groups() if mode == "neuron" else model.parameters()
    opt = ExtendedKalmanFilter(groups, mode=mode)  # type: ignore[arg-type]
    for x, mask, y in rmlp_batches(3):
        assert not opt.step(closure_for(model, opt, x.double(), mask, target=y.double())).skipped
    p = opt.dense_covariance()
    block_id = torch.empty(opt.num_weights, dtype=torch.long)
    offset = 0
    for j, par in enumerate(opt.params):
        rows = par.shape[0] if mode == "neuron" else 1
        ids = torch.arange(rows).repeat_interleave(par.numel() // rows)
        # neuron blocks are shared across the tensors of a group (layer): key by (group, neuron)
        group = next(g for g, grp in enumerate(opt.param_groups) if any(q is par for q in grp["params"]))
        block_id[offset : offset + par.numel()] = (group * 1000 + ids) if mode == "neuron" else j
        offset += par.numel()
    off_block = block_id[:, None] != block_id[None, :]
    assert torch.count_nonzero(p[off_block]) == 0
    assert torch.count_nonzero(p[~off_block] - torch.diag(p).diag()[~off_block]) > 0  # blocks did correlate


@pytest.mark.parametrize(("mode", "steps"), [("global", 500), ("layer", 150), ("neuron", 150)])
def test_covariance_stays_symmetric_positive_definite(mode: str, steps: int) -> None:
    model = small_rmlp()
    groups = model.layer_param_groups() if mode == "neuron" else model.parameters()
    opt = ExtendedKalmanFilter(groups, mode=mode)  # type: ignore[arg-type]  # default p0, q, r schedules
    for i, (x, mask, y) in enumerate(rmlp_batches(steps, batch=2), start=1):
        assert not opt.step(closure_for(model, opt, x, mask, target=y)).skipped
        if i % 50 == 0:
            for cov in opt._covariances():
                assert cov.dtype == torch.float64
                assert torch.equal(cov, cov.mT)
                assert float(torch.linalg.eigvalsh(cov).min()) > 0
    assert all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.parametrize("mode", ["global", "neuron"])
def test_checkpoint_round_trip_resumes_exactly(mode: str) -> None:
    batches = rmlp_batches(8)

    def build() -> tuple[RecurrentMLP, ExtendedKalmanFilter]:
        model = small_rmlp()  # float32 weights
        groups = model.layer_param_groups() if mode == "neuron" else model.parameters()
        return model, ExtendedKalmanFilter(groups, anneal_steps=6, mode=mode)  # type: ignore[arg-type]

    ref_model, ref_opt = build()
    for x, mask, y in batches:
        ref_opt.step(closure_for(ref_model, ref_opt, x, mask, target=y))

    model, opt = build()
    for x, mask, y in batches[:3]:
        opt.step(closure_for(model, opt, x, mask, target=y))
    buffer = io.BytesIO()
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict()}, buffer)
    del model, opt
    buffer.seek(0)
    checkpoint = torch.load(buffer, weights_only=True)
    model, opt = build()
    model.load_state_dict(checkpoint["model"])
    opt.load_state_dict(checkpoint["optimizer"])
    for cov in opt._covariances():
        assert cov.dtype == torch.float64
    assert opt.state[opt.params[0]]["step"] == 3
    for x, mask, y in batches[3:]:
        opt.step(closure_for(model, opt, x, mask, target=y))

    assert torch.equal(flat_weights(model), flat_weights(ref_model))
    assert torch.equal(opt.dense_covariance(), ref_opt.dense_covariance())
    ref_state, state = ref_opt.state[ref_opt.params[0]], opt.state[opt.params[0]]
    assert (state["step"], state["q"], state["r"]) == (ref_state["step"], ref_state["q"], ref_state["r"])


def test_load_state_dict_rejects_other_layout() -> None:
    model = small_rmlp()
    opt = ExtendedKalmanFilter(model.parameters(), mode="layer")
    x, mask, y = rmlp_batches(1)[0]
    opt.step(closure_for(model, opt, x, mask, target=y))
    saved = opt.state_dict()
    saved["param_groups"][0]["mode"] = "global"
    with pytest.raises(ValueError, match="saved covariance"):
        ExtendedKalmanFilter(model.parameters(), mode="layer").load_state_dict(saved)


@pytest.mark.parametrize("broken", ["innovation", "jacobian", "covariance"])
def test_non_finite_measurement_skips_update(broken: str) -> None:
    model = small_rmlp()
    opt = ExtendedKalmanFilter(model.parameters())
    batches = rmlp_batches(2)
    x, mask, y = batches[0]
    opt.step(closure_for(model, opt, x, mask, target=y))
    if broken == "covariance":
        opt._covariances()[0][0, 3, 5] = float("nan")
    w_before, p_before = flat_weights(model).clone(), opt.dense_covariance().clone()

    x, mask, y = batches[1]
    good = closure_for(model, opt, x, mask, target=y)

    def closure() -> EKFMeasurement:
        meas = good()
        xi, jac = meas.innovation.clone(), meas.jacobian.clone()  # type: ignore[union-attr]
        if broken == "innovation":
            xi[1, 0] = float("nan")
        elif broken == "jacobian":
            jac[0, 1, 7] = float("inf")
        return EKFMeasurement(xi, jac)

    with pytest.warns(RuntimeWarning, match="skipped update"):
        result = opt.step(closure)
    assert result.skipped and torch.isnan(result.nis)
    assert torch.equal(flat_weights(model), w_before)
    torch.testing.assert_close(opt.dense_covariance(), p_before, rtol=0, atol=0, equal_nan=True)
    state = opt.state[opt.params[0]]
    assert (state["step"], state["skipped"]) == (1, 1)


def test_closure_contract_variants_agree() -> None:
    x, mask, y = rmlp_batches(1)[0]
    results = []
    for variant in ("flat", "tuple", "per_parameter"):
        model = small_rmlp(dtype=torch.float64)
        opt = ExtendedKalmanFilter(model.parameters())

        def closure(model: nn.Module = model, opt: ExtendedKalmanFilter = opt, variant: str = variant) -> object:
            y_hat, jac = batched_jacobian(model, x.double(), mask, params=opt.params)
            xi = y.double() - y_hat  # (B, m)
            if variant == "tuple":
                return xi, jac.reshape(-1, opt.num_weights)
            if variant == "per_parameter":
                parts = jac.split([p.numel() for p in opt.params], dim=-1)
                return EKFMeasurement(
                    xi, [j.reshape(*xi.shape, *p.shape) for j, p in zip(parts, opt.params, strict=True)]
                )
            return EKFMeasurement(xi, jac)

        result = opt.step(closure)  # type: ignore[arg-type]
        assert isinstance(result, EKFStepResult) and result.num_outputs == 8
        results.append(flat_weights(model))
    torch.testing.assert_close(results[1], results[0], rtol=0, atol=0)
    torch.testing.assert_close(results[2], results[0], rtol=0, atol=0)


def test_bad_closures_and_arguments_raise() -> None:
    model = small_rmlp()
    opt = ExtendedKalmanFilter(model.parameters())
    with pytest.raises(ValueError, match="needs a closure"):
        opt.step()
    with pytest.raises(ValueError, match="must return"):
        opt.step(lambda: torch.zeros(()))
    with pytest.raises(ValueError, match="expected"):
        opt.step(lambda: (torch.zeros(4), torch.zeros(4, 3)))
    with pytest.raises(ValueError, match="p0"):
        ExtendedKalmanFilter(model.parameters(), p0=0.0)
    with pytest.raises(ValueError, match="q_min"):
        ExtendedKalmanFilter(model.parameters(), q=1e-3, q_min=1e-2)
    with pytest.raises(ValueError, match="r_min=0"):
        ExtendedKalmanFilter(model.parameters(), r_min=0.0)
    with pytest.raises(ValueError, match="mode"):
        ExtendedKalmanFilter(model.parameters(), mode="diagonal")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="leading size"):
        ExtendedKalmanFilter(model.parameters(), mode="neuron")
    with pytest.raises(ValueError, match="one setting for all groups"):
        groups = model.layer_param_groups()
        groups[1]["r"] = 5.0
        ExtendedKalmanFilter(groups)


def test_annealing_schedule() -> None:
    model = small_rmlp()
    opt = ExtendedKalmanFilter(model.parameters(), r=1.0, r_min=0.01, q=1e-2, q_min=1e-6, anneal_steps=4)
    seen = []
    for x, mask, y in rmlp_batches(6):
        result = opt.step(closure_for(model, opt, x, mask, target=y))
        seen.append((result.q, result.r))
    assert seen[0] == (1e-2, 1.0)
    assert seen[2] == pytest.approx((1e-4, 0.1))  # halfway: geometric mean
    assert seen[4] == (1e-6, 0.01) and seen[5] == (1e-6, 0.01)  # floor from anneal_steps on


def test_predictive_variance_matches_dense_formula() -> None:
    model = small_rmlp(dtype=torch.float64)
    opt = ExtendedKalmanFilter(model.layer_param_groups(), mode="neuron", r=0.2, r_min=0.2)
    x, mask, y = rmlp_batches(2)[0]
    opt.step(closure_for(model, opt, x.double(), mask, target=y.double()))
    _, jac = batched_jacobian(model, x.double(), mask, params=opt.params)  # (B, m, n)
    var = opt.predictive_variance(jac)
    assert var.shape == (4, 2) and var.dtype == torch.float64
    g = jac.reshape(-1, opt.num_weights)
    expected = torch.diag(g @ opt.dense_covariance() @ g.T) + 0.2
    torch.testing.assert_close(var.reshape(-1), expected, rtol=1e-10, atol=0)
    torch.testing.assert_close(opt.predictive_variance(g, include_noise=False), expected - 0.2)


def test_step_through_lightning_manual_optimisation() -> None:
    lightning = pytest.importorskip("lightning.pytorch")
    batches = rmlp_batches(3)
    seen: list[EKFStepResult] = []

    class Task(lightning.LightningModule):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__()
            self.automatic_optimization = False
            self.model = small_rmlp()
            self.hook_calls = 0

        def training_step(self, batch: tuple[Tensor, Tensor, Tensor], batch_idx: int) -> None:
            x, mask, y = batch
            opt = self.optimizers()
            seen.append(opt.step(closure=closure_for(self.model, opt.optimizer, x, mask, target=y)))

        def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
            self.hook_calls += 1

        def configure_optimizers(self) -> ExtendedKalmanFilter:
            return ExtendedKalmanFilter(self.model.parameters())

        def train_dataloader(self) -> DataLoader[tuple[Tensor, ...]]:
            x, mask, y = (torch.cat(parts) for parts in zip(*batches, strict=True))
            return DataLoader(TensorDataset(x, mask, y), batch_size=4)

    task = Task()
    trainer = lightning.Trainer(
        max_epochs=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(task)
    assert task.hook_calls == 3
    assert len(seen) == 3 and all(isinstance(r, EKFStepResult) and not r.skipped for r in seen)
    opt = trainer.optimizers[0]
    assert opt.state[opt.params[0]]["step"] == 3
