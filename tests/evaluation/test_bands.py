"""Band scores (coverage, width, negative log-likelihood) and their split-conformal calibration."""

from __future__ import annotations

import math

import pytest
import torch

from dlfd_lightning.evaluation.bands import Z95, BandErrors, Bands, fit_band_scale


def _poses(positions: list[list[float]]) -> torch.Tensor:
    """(B, 1, 7) poses with the identity quaternion and the given positions."""
    pos = torch.tensor(positions, dtype=torch.float64)[:, None]  # (B, 1, 3)
    quat = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64).expand(len(positions), 1, 4)
    return torch.cat([quat, pos], dim=-1)


def test_band_scores_by_hand() -> None:
    metric = BandErrors(horizon=1)
    pred = _poses([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    true = _poses([[1.0, 0.0, 5.0], [1.0, 1.0, 1.0]])
    std = torch.zeros(2, 1, 7, dtype=torch.float64)
    std[..., 4:] = 1.0  # the position's std; the quaternion has no band and is not counted
    metric.update(pred, std, true, torch.ones(2, 1, dtype=torch.bool))
    out = {k: float(v.reshape(-1)[0]) for k, v in metric.compute().items()}  # torchmetrics squeezes H = 1
    # errors 1, 0, 5 | 0, 0, 0: all but the 5 lie within 1.96
    assert out["cover95"] == pytest.approx(100 * 5 / 6)
    assert out["width_mm"] == pytest.approx(2 * Z95)
    nll = [0.5 * math.log(2 * math.pi) + 0.5 * e**2 for e in (1, 0, 5, 0, 0, 0)]
    assert out["nll"] == pytest.approx(sum(nll) / 6)


def test_labels_past_the_trial_end_and_elements_without_a_band_do_not_count() -> None:
    metric = BandErrors(horizon=2)
    pred = torch.zeros(1, 2, 7, dtype=torch.float64)
    true = torch.zeros(1, 2, 7, dtype=torch.float64)
    true[0, 1, 4:] = 100.0  # far outside, but at a step that does not exist
    std = torch.ones(1, 2, 7, dtype=torch.float64)
    std[..., 6] = 0.0  # z has no band
    true[0, 0, 6] = 100.0  # ... so its error does not count either
    metric.update(pred, std, true, torch.tensor([[True, False]]))
    out = metric.compute()
    assert float(out["cover95"][0]) == 100.0 and float(metric.elements[0]) == 2 and float(metric.elements[1]) == 0


def test_conformal_factor_is_the_finite_sample_quantile() -> None:
    ratios = torch.arange(1.0, 20.0, dtype=torch.float64).reshape(19, 1, 1).expand(19, 1, 7).clone()
    counted = torch.ones(19, 1, 7, dtype=torch.bool)
    counted[:, :, 0] = False  # an element with no ratios keeps the factor 1
    scale = fit_band_scale(ratios, counted)
    # n = 19: rank ceil(20 * 0.95) = 19, the largest ratio
    assert scale[0, 1:] == pytest.approx(torch.full((6,), 19 / Z95, dtype=torch.float64))
    assert float(scale[0, 0]) == 1.0
    fewer = fit_band_scale(ratios[:9], counted[:9])  # n = 9: rank ceil(9.5) = 10 > 9, clipped to the largest
    assert float(fewer[0, 1]) == pytest.approx(9 / Z95)


def test_calibration_recovers_a_known_scale_and_then_covers_95_percent() -> None:
    torch.manual_seed(0)
    std = torch.full((4000, 2, 7), 0.5, dtype=torch.float64)
    true_sigma = torch.tensor([1.0, 3.0], dtype=torch.float64)[None, :, None]  # the model is 2x and 6x too sure
    pred = torch.zeros(4000, 2, 7, dtype=torch.float64)
    label = torch.randn(4000, 2, 7, dtype=torch.float64) * true_sigma
    mask = torch.ones(4000, 2, dtype=torch.bool)
    bands = Bands(horizon=2)
    bands.fit_on_validation = True
    bands.update("val", pred[:2000], std[:2000], label[:2000], mask[:2000])
    bands.compute("val", [1, 2])
    scale = bands.finish_fit()
    assert scale is not None and bool(bands.calibrated) and not bands.fit_on_validation
    assert scale[0, 4:] == pytest.approx(torch.full((3,), 2.0, dtype=torch.float64), rel=0.08)
    assert scale[1, 4:] == pytest.approx(torch.full((3,), 6.0, dtype=torch.float64), rel=0.08)
    bands.update("test", pred[2000:], std[2000:], label[2000:], mask[2000:])
    out = bands.compute("test", [1, 2])
    assert out["cover95"] < 70 and out["cover95@2"] < 30  # the raw band is far too narrow
    assert 93 < out["cover95_cal"] < 97 and 93 < out["cover95_cal@2"] < 97
    assert out["width_mm_cal@2"] == pytest.approx(3 * out["width_mm_cal"], rel=0.1)
    assert out["nll_cal"] < out["nll"]
    torch.testing.assert_close(bands.band_std(std[:1]), std[:1] * scale)


def test_an_uncalibrated_band_reports_raw_figures_only() -> None:
    bands = Bands(horizon=1)
    pose = torch.zeros(3, 1, 7, dtype=torch.float64)
    bands.update("test", pose, torch.ones_like(pose), pose, torch.ones(3, 1, dtype=torch.bool))
    assert set(bands.compute("test", [1])) == {"cover95", "width_mm", "nll"}
    assert bands.finish_fit() is None  # nothing collected: nothing fitted
    torch.testing.assert_close(bands.band_std(torch.ones(1, 1, 7)), torch.ones(1, 1, 7))


def test_band_scores_accumulate_over_batches_per_step() -> None:
    metric = BandErrors(horizon=2)
    std = torch.full((1, 2, 7), 2.0, dtype=torch.float64)  # a std of 2: its log enters the NLL
    pred = torch.full((1, 2, 7), 10.0, dtype=torch.float64)
    true = pred.clone()
    true[0, 0, 4] += Z95 * 2.0  # exactly on the band's edge: inside
    true[0, 1, 4:] += 100.0  # step 2: far outside
    metric.update(pred, std, true, torch.ones(1, 2, dtype=torch.bool))
    metric.update(pred, std, pred, torch.tensor([[True, False]]))  # a second batch: step 2 does not exist
    out = {k: v.tolist() for k, v in metric.compute().items()}
    assert metric.elements.tolist() == [6.0, 3.0]
    assert out["cover95"] == pytest.approx([100.0, 0.0])
    assert out["width_mm"] == pytest.approx([4 * Z95, 4 * Z95])
    base = 0.5 * math.log(2 * math.pi) + math.log(2.0)
    assert out["nll"][0] == pytest.approx(base + 0.5 * Z95**2 / 6)
    assert out["nll"][1] == pytest.approx(base + 0.5 * 50.0**2)
    lone = BandErrors(horizon=1)  # one element: the mean divides by 1
    lone.update(
        pred[:, :1], std[:, :1] * torch.tensor([0, 0, 0, 0, 1, 0, 0.0]), pred[:, :1], torch.ones(1, 1, dtype=torch.bool)
    )
    assert float(lone.compute()["width_mm"]) == pytest.approx(4 * Z95)
    assert metric.inside.dtype == metric.sum_nll.dtype == torch.float64


def test_bad_shapes_are_named() -> None:
    metric = BandErrors(horizon=2)
    pose = torch.zeros(3, 2, 7)
    with pytest.raises(
        ValueError, match=r"^BandErrors\(horizon=2\) takes \(B, 2, 7\) poses and stds, got \(3, 1, 7\) and \(3, 2, 7\)$"
    ):
        metric.update(pose[:, :1], pose, pose, torch.ones(3, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"got \(3, 2, 7\) and \(3, 2, 6\)$"):
        metric.update(pose, pose[..., :6], pose, torch.ones(3, 2, dtype=torch.bool))
    with pytest.raises(
        ValueError, match=r"^ratios and counted must both be \(N, H, 7\), got \(3, 2, 7\) and \(3, 2\)$"
    ):
        fit_band_scale(pose, torch.ones(3, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"got \(2, 7\) and \(2, 7\)$"):
        fit_band_scale(pose[0], torch.ones(2, 7, dtype=torch.bool))


def test_the_conformal_rank_is_ceil_of_n_plus_one_times_the_level() -> None:
    ratios = torch.arange(1.0, 40.0, dtype=torch.float64).reshape(39, 1, 1).expand(39, 1, 7).clone()
    scale = fit_band_scale(ratios, torch.ones(39, 1, 7, dtype=torch.bool))
    assert scale.dtype == torch.float64
    assert float(scale[0, 4]) == pytest.approx(38 / Z95)  # n = 39: rank ceil(40 * 0.95) = 38


def test_calibration_uses_validation_labels_that_exist_and_elements_with_a_band() -> None:
    bands = Bands(horizon=1)
    assert not bands.fit_on_validation and bands.scale.dtype == torch.float64
    pred = torch.full((40, 1, 7), 5.0, dtype=torch.float64)
    std = torch.ones(40, 1, 7, dtype=torch.float64)
    std[..., 5] = 0.0  # y has no band
    label = pred.clone()
    label[:20, 0, 4] += 1.0  # the labels that exist err by 1 in x
    label[20:, 0, 4:] += 1000.0  # the others are past the trial's end
    mask = torch.zeros(40, 1, dtype=torch.bool)
    mask[:20] = True
    bands.update("val", pred, std, label, mask)  # not asked to fit: collects nothing
    assert bands.finish_fit() is None
    bands.fit_on_validation = True
    bands.update("test", pred, std, label, mask)  # the test trials never calibrate
    assert bands.finish_fit() is None and bands.fit_on_validation
    bands.update("val", pred, std, label, mask)
    scale = bands.finish_fit()
    assert scale is not None
    assert float(scale[0, 4]) == pytest.approx(1.0 / Z95)  # from the 20 existing labels only
    assert float(scale[0, 5]) == 1.0  # no band, no ratios: unchanged


def _deferral_windows(overshoot: float, trials: int = 4, per_trial: int = 30) -> dict[str, torch.Tensor]:
    """Windows of a few trials: labels, the baseline off them, the model at ``overshoot`` times its error."""
    gen = torch.Generator().manual_seed(0)
    n = trials * per_trial
    true = torch.zeros(n, 2, 7, dtype=torch.float64)
    true[..., 0] = 1.0
    true[..., 4:] = torch.randn(n, 2, 3, generator=gen, dtype=torch.float64)
    ref = true.clone()
    ref[..., 4:] += torch.randn(n, 2, 3, generator=gen, dtype=torch.float64)
    model = true + overshoot * (ref - true)
    std = torch.full((n, 2, 7), 0.5, dtype=torch.float64)
    trial = torch.arange(trials).repeat_interleave(per_trial)
    return {"pose": model, "std": std, "true": true, "ref": ref, "trial": trial}


@pytest.mark.parametrize(("overshoot", "trust"), [(2.0, 0.0), (0.0, 1.0)])
def test_a_band_that_defers_chooses_on_the_validation_windows(overshoot: float, trust: float) -> None:
    w = _deferral_windows(overshoot)
    bands = Bands(horizon=2)
    bands.enable_deferral()
    assert bands.defers and "trust" in bands.state_dict()
    # before calibration the model's poses pass unchanged
    assert torch.equal(bands.defer(w["pose"], w["ref"], w["std"]), w["pose"])
    bands.fit_on_validation = True
    mask = torch.ones(len(w["trial"]), 2, dtype=torch.bool)
    for part in torch.arange(len(w["trial"])).chunk(3):  # over batches
        bands.update(
            "val", w["pose"][part], w["std"][part], w["true"][part], mask[part], w["ref"][part], w["trial"][part]
        )
    bands.finish_fit()
    assert bands.deferral().trust == (trust, trust)
    deferred = bands.defer(w["pose"], w["ref"], bands.band_std(w["std"]))
    if trust == 0.0:  # the model overshoots everywhere: it defers, and is the baseline exactly
        assert torch.equal(deferred, w["ref"])
    else:  # the model is the labels: kept
        torch.testing.assert_close(deferred[..., 4:], w["pose"][..., 4:])
    # the band is fitted around the deferred poses: it covers 95% of them
    inside = (deferred - w["true"]).abs()[..., 4:] <= Z95 * bands.band_std(w["std"])[..., 4:]
    assert 0.94 <= float(inside.double().mean()) <= 0.99


def test_a_band_that_does_not_defer_keeps_the_models_poses() -> None:
    w = _deferral_windows(2.0)
    bands = Bands(horizon=2)
    assert not bands.defers and "trust" not in bands.state_dict()
    bands.fit_on_validation = True
    bands.update("val", w["pose"], w["std"], w["true"], torch.ones(len(w["trial"]), 2, dtype=torch.bool))
    bands.finish_fit()
    assert torch.equal(bands.defer(w["pose"], w["ref"], w["std"]), w["pose"])
