import dataclasses

import pytest
import torch

from dlfd_lightning.optim import EKFSettings, ExtendedKalmanFilter


def test_settings_are_frozen_and_checked_on_creation() -> None:
    settings = EKFSettings(p0=1.0, mode="neuron")
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.p0 = 2.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="p0 must be > 0"):
        EKFSettings(p0=0.0)


def test_the_filter_takes_the_settings_or_flat_changes_alike() -> None:
    params = [torch.nn.Parameter(torch.zeros(3))]
    by_object = ExtendedKalmanFilter(params, EKFSettings(r=0.5, r_min=0.1, anneal_steps=7))
    by_name = ExtendedKalmanFilter(params, r=0.5, r_min=0.1, anneal_steps=7)
    assert by_object.settings == by_name.settings
    assert by_object.param_groups[0].keys() == by_name.param_groups[0].keys()
    assert {k: by_object.param_groups[0][k] for k in EKFSettings.names()} == EKFSettings(
        r=0.5, r_min=0.1, anneal_steps=7
    ).group_defaults()
    with pytest.raises(TypeError):
        ExtendedKalmanFilter(params, p_zero=1.0)


def test_from_mapping_picks_the_settings_of_flat_hyperparameters() -> None:
    hparams = {"p0": 1.0, "q": 1e-3, "hidden_sizes": (20,), "mode": "layer"}
    assert EKFSettings.from_mapping(hparams) == EKFSettings(p0=1.0, q=1e-3, mode="layer")
