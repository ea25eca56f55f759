"""Band scores (coverage, width, negative log-likelihood) and their split-conformal calibration."""

from __future__ import annotations

import math

import pytest
import torch

from dlfd_lightning.bands import Z95, BandErrors, Bands, fit_band_scale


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
