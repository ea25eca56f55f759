"""Cross-validation by trial: the folds, the out-of-fold figures, the paired interval, the deferral, the report."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlfd_lightning.apps.cv.compare import compare
from dlfd_lightning.apps.cv.config import (
    CrossValidation,
    apply_overrides,
    default_val_trials,
    encoder_recipe,
    fold_split,
    forward_folds,
    forward_split,
    outer_folds,
    predictions_path,
    read_fit_config,
)
from dlfd_lightning.apps.cv.options import parse_trials
from dlfd_lightning.apps.cv.report import collect, cv_steps, write_report
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.settings import flatten_settings
from dlfd_lightning.evaluation.bands import Z95
from dlfd_lightning.evaluation.deferral import Deferral, choose_deferral
from dlfd_lightning.evaluation.online_gate import OnlineGate, choose_gate
from dlfd_lightning.evaluation.out_of_fold import (
    Predictions,
    band_cover,
    bootstrap_ratio,
    change,
    trial_motion,
    trial_sums,
)

REPO = Path(__file__).resolve().parents[3]
H = 3


def unit_quat(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def make_predictions(trials: list[int], per_trial: int = 12, seed: int = 0, model_noise: float = 0.5) -> Predictions:
    """Windows of ``trials``: labels, last_command a little off them, the model closer or farther, a band."""
    rng = np.random.default_rng(seed)
    n = len(trials) * per_trial
    true = np.concatenate([np.repeat(unit_quat(n, rng)[:, None], H, 1), rng.normal(size=(n, H, 3))], -1)
    ref = true + np.concatenate([np.zeros((n, H, 4)), rng.normal(scale=1.0, size=(n, H, 3))], -1)
    model = true + np.concatenate([np.zeros((n, H, 4)), rng.normal(scale=model_noise, size=(n, H, 3))], -1)
    mask = np.ones((n, H), dtype=bool)
    mask[per_trial - 1 :: per_trial, 1:] = False  # each trial's last window: its later labels are past the end
    poses = {"model": model, "last_command": ref, "constant_velocity": ref + 0.5, "persistence": ref + 1.0}
    std = np.full((n, H, 7), 0.5 * model_noise + 0.1)
    return Predictions(np.repeat(trials, per_trial), np.tile(np.arange(per_trial), len(trials)), true, mask, poses, std)


# The folds ------------------------------------------------------------------------------------------------


def test_outer_folds_partition_the_trials_and_follow_the_seed() -> None:
    trials = list(range(1, 51))
    folds = outer_folds(trials, 5, seed=0)
    assert sorted(t for fold in folds for t in fold) == trials  # each trial in exactly one fold
    assert [len(f) for f in folds] == [10] * 5
    assert outer_folds(trials, 5, seed=0) == folds
    assert outer_folds(trials, 5, seed=1) != folds
    assert [len(f) for f in outer_folds(list(range(1, 13)), 5, 0)] == [3, 3, 2, 2, 2]  # nearly equal sizes
    with pytest.raises(DatasetError, match="--folds"):
        outer_folds(trials[:3], 4, 0)


def test_a_folds_validation_comes_from_its_own_training_trials() -> None:
    trials = list(range(1, 51))
    for k, held in enumerate(outer_folds(trials, 5, 0)):
        split = fold_split(trials, held, 5, 0, k)
        assert split["test_trials"] == held
        assert len(split["val_trials"]) == 5
        assert not set(split["val_trials"]) & set(held)
        assert not set(split["train_trials"]) & (set(held) | set(split["val_trials"]))
        assert sorted(split["train_trials"] + split["val_trials"] + held) == trials
    # the folds draw different validation trials
    assert fold_split(trials, [1], 5, 0, 0)["val_trials"] != fold_split(trials, [1], 5, 0, 1)["val_trials"]
    with pytest.raises(DatasetError, match="--val_trials"):
        fold_split(trials[:4], [1, 2], 2, 0, 0)


def test_forward_folds_train_on_the_past_alone() -> None:
    trials = list(range(1, 51))
    folds = forward_folds(trials, 10, 20)
    assert folds == [list(range(21, 31)), list(range(31, 41)), list(range(41, 51))]
    for held in folds:
        split = forward_split(trials, held, 5)
        assert split["test_trials"] == held
        # every trial it learns or chooses from was recorded before the block; the newest of them validate
        assert max(split["train_trials"] + split["val_trials"]) < min(held)
        assert split["val_trials"] == list(range(min(held) - 5, min(held)))
        assert split["train_trials"] == list(range(1, min(held) - 5))
    assert forward_folds([3, 1, 2, 7, 5, 9, 8], 2, 3) == [[5, 7], [8, 9]]  # by number, the last block shorter
    assert forward_folds(range(1, 12), 10, 5) == [list(range(6, 12))]
    with pytest.raises(DatasetError, match="--first 50"):
        forward_folds(trials, 10, 50)
    with pytest.raises(DatasetError, match=r"--val_trials .* before the block 21-30"):
        forward_split(trials, folds[0], 20)
    cv = CrossValidation(config={}, encoder=None, trials=tuple(trials), folds=3, seed=0, val_trials=5, blank=False,
                         out=Path("x"), source="r.yaml", scheme="forward")  # fmt: skip
    assert cv.held_out() == dict(enumerate(folds)) and cv.split(2) == forward_split(trials, folds[2], 5)
    assert cv.folds_of()["scheme"] == "forward" and cv.folds_of()["first"] == 20
    shuffled = CrossValidation(**{**cv.__dict__, "scheme": "shuffled", "folds": 5})
    assert shuffled.split(1) == fold_split(trials, outer_folds(trials, 5, 0)[1], 5, 0, 1)


def test_a_fold_validates_on_as_many_trials_as_the_config() -> None:
    assert default_val_trials({"val_trials": [41, 42, 43, 44, 45]}, 50, 5) == 5  # the config lists them
    assert default_val_trials({"val_fraction": 0.2}, 50, 5) == 8  # 20% of a fold's 40 training trials
    assert default_val_trials({}, 50, 5) == 12  # the split's default val_fraction, 0.3
    assert default_val_trials({"val_fraction": 0.0}, 6, 3) == 1  # at least one to stop early on


def test_trials_parse_from_ranges_and_lists() -> None:
    assert parse_trials("1-5") == [1, 2, 3, 4, 5]
    assert parse_trials("1-3,7,9-10") == [1, 2, 3, 7, 9, 10]
    assert parse_trials("[4, 2, 2]") == [2, 4]
    with pytest.raises(DatasetError, match="--trials 'a-b'"):
        parse_trials("a-b")


# Configs and the encoder's recipe -------------------------------------------------------------------------


def test_overrides_reach_the_encoder_only_where_the_stages_share_them() -> None:
    config = read_fit_config(REPO / "configs" / "dlfd" / "best_history_ensemble.yaml", "--config")
    overrides = {"data.source.root": "/elsewhere", "data.windows.horizon": 5, "trainer.max_epochs": 2,
                 "data.frames.image_size": [24, 32], "model.init_args.members": 2}  # fmt: skip
    predictor = apply_overrides(config, overrides, shared_only=False)
    encoder = encoder_recipe(predictor, None, "--config")
    assert encoder is not None  # a zoo encoder is retrained from its entry's config
    assert flatten_settings(encoder["data"])["test_trials"] == [46, 47, 48, 49, 50]  # the entry's own split
    encoder = apply_overrides(encoder, overrides, shared_only=True)
    flat_p, flat_e = flatten_settings(predictor["data"]), flatten_settings(encoder["data"])
    assert flat_p["root"] == flat_e["root"] == "/elsewhere"
    assert flat_p["image_size"] == flat_e["image_size"] == [24, 32]
    assert flat_p["horizon"] == 5 and flat_e["horizon"] == 25  # the predictor's target is its own
    assert predictor["model"]["init_args"]["members"] == 2 and "members" not in encoder["model"].get("init_args", {})
    assert encoder["trainer"]["max_epochs"] == 2
    with pytest.raises(DatasetError, match="--nonsense"):
        apply_overrides(config, {"nonsense": 1}, shared_only=False)


def test_an_encoder_checkpoint_needs_its_recipe(tmp_path: Path) -> None:
    config = read_fit_config(REPO / "configs" / "dlfd" / "best_history_ensemble.yaml", "--config")
    config = apply_overrides(config, {"data.frames.encoder_ckpt": str(tmp_path / "enc.ckpt")}, shared_only=False)
    with pytest.raises(DatasetError, match="--encoder_config"):
        encoder_recipe(config, None, "--config")
    assert encoder_recipe(config, str(REPO / "configs" / "quickstart.yaml"), "--config") is not None
    one_stage = read_fit_config(REPO / "configs" / "quickstart.yaml", "--config")
    assert encoder_recipe(one_stage, None, "--config") is None
    (tmp_path / "bad.yaml").write_text("trainer: {}\n")
    with pytest.raises(DatasetError, match=r"bad\.yaml: not a fit config"):
        read_fit_config(tmp_path / "bad.yaml", "--config")


# Out-of-fold figures --------------------------------------------------------------------------------------


def test_trial_sums_and_the_pooled_change_by_hand() -> None:
    pred = make_predictions([4, 2, 9])
    trials, sums, counts = trial_sums(pred, "model")
    assert trials.tolist() == [2, 4, 9]
    for i, trial in enumerate(trials):
        rows = pred.trial == trial
        err = np.linalg.norm(pred.poses["model"][rows][..., 4:] - pred.true[rows][..., 4:], axis=-1)
        np.testing.assert_allclose(sums[i], (err * pred.mask[rows]).sum(0))
        np.testing.assert_array_equal(counts[i], pred.mask[rows].sum(0))
    _, ref, _ = trial_sums(pred, "last_command")
    all_model = np.linalg.norm(pred.poses["model"][..., 4:] - pred.true[..., 4:], axis=-1)[pred.mask[:, 2], 2]
    all_ref = np.linalg.norm(pred.poses["last_command"][..., 4:] - pred.true[..., 4:], axis=-1)[pred.mask[:, 2], 2]
    assert change(sums, ref)[2] == pytest.approx(all_model.mean() / all_ref.mean() - 1.0)


def test_the_paired_bootstrap_interval_by_hand() -> None:
    rng = np.random.default_rng(5)
    model, ref = rng.uniform(1, 2, size=(6, H)), rng.uniform(1, 2, size=(6, H))
    low, high = bootstrap_ratio(model, ref, level=0.9, draws=500, seed=7)
    picks = np.random.default_rng(7).integers(0, 6, size=(500, 6))
    ratios = np.array([[model[p, h].sum() / ref[p, h].sum() for h in range(H)] for p in picks])  # (D, H)
    np.testing.assert_allclose(low, np.quantile(ratios, 0.05, axis=0))
    np.testing.assert_allclose(high, np.quantile(ratios, 0.95, axis=0))
    assert np.all(low < model.sum(0) / ref.sum(0)) and np.all(model.sum(0) / ref.sum(0) < high)
    # every trial changed alike: nothing to resample, the interval is that change
    low, high = bootstrap_ratio(0.8 * ref, ref)
    np.testing.assert_allclose([low, high], 0.8)


def test_band_cover_by_hand() -> None:
    pred = make_predictions([1, 2])
    pooled, trials, per_trial = band_cover(pred)
    inside = np.abs(pred.poses["model"][..., 4:] - pred.true[..., 4:]) <= Z95 * pred.std[..., 4:]  # type: ignore[index]
    first = pred.trial == 1
    assert per_trial[0, 0] == pytest.approx(100 * inside[first][:, 0].mean())
    assert pooled[0] == pytest.approx(100 * inside[:, 0].mean())
    # a later step counts only the labels that exist (each trial's last window has none there)
    counted = pred.mask[first][:, 2]
    assert per_trial[0, 2] == pytest.approx(100 * inside[first][counted, 2].mean())
    assert trials.tolist() == [1, 2]
    with pytest.raises(DatasetError, match="no band"):
        band_cover(Predictions(pred.trial, pred.t, pred.true, pred.mask, pred.poses))


def test_speed_and_lead_from_the_baselines() -> None:
    pred = make_predictions([1, 2])
    cur = pred.true[:, 0].copy()  # d[t]
    prev = cur.copy()
    prev[:, 4:] -= [0.3, 0.0, 0.4]  # d[t-1]: a step of 0.5 mm
    sent = cur.copy()
    sent[:, 4:] += [0.0, 1.2, 0.0]  # f[t-1]: 1.2 mm ahead of the pose
    poses = {
        "persistence": np.repeat(cur[:, None], H, 1),
        "constant_velocity": np.repeat((2 * cur - prev)[:, None], H, 1),
        "last_command": np.repeat((sent + cur - prev)[:, None], H, 1),
    }
    trials, speed, lead = trial_motion(Predictions(pred.trial, pred.t, pred.true, pred.mask, poses))
    assert trials.tolist() == [1, 2]
    np.testing.assert_allclose(speed, 0.5)
    np.testing.assert_allclose(lead, 1.2)  # f[t-1] - d[t]: the lead of the command over the pose


def test_predictions_round_trip_and_bad_files(tmp_path: Path) -> None:
    pred = make_predictions([3, 1])
    pred.save(tmp_path / "p.npz")
    back = Predictions.load(tmp_path / "p.npz")
    assert set(back.poses) == set(pred.poses)
    for name in pred.poses:
        np.testing.assert_array_equal(back.poses[name], pred.poses[name])
    np.testing.assert_array_equal(back.std, pred.std)  # type: ignore[arg-type]
    np.testing.assert_array_equal(back.mask, pred.mask)
    assert not list(tmp_path.glob("*.part"))
    (tmp_path / "bad.npz").write_bytes(b"not numpy")
    with pytest.raises(DatasetError, match=r"bad\.npz: not a predictions file"):
        Predictions.load(tmp_path / "bad.npz")


# The deferral ---------------------------------------------------------------------------------------------


def test_a_model_that_always_defers_equals_last_command_exactly() -> None:
    pred = make_predictions([1, 2, 3])
    model, ref = pred.poses["model"], pred.poses["last_command"]
    for deferral in (Deferral((0.0,) * H, (0.0,) * H), Deferral((1.0,) * H, (float("inf"),) * H)):
        np.testing.assert_array_equal(deferral.apply(model, ref, pred.std), ref)
    kept = Deferral.identity(H).apply(model, ref, pred.std)
    np.testing.assert_allclose(kept[..., 4:], model[..., 4:], atol=1e-12)
    # q and -q are one rotation: a flipped quaternion blends as the same one
    flipped = model.copy()
    flipped[..., :4] *= -1
    half = Deferral((0.5,) * H, (0.0,) * H)
    np.testing.assert_allclose(half.apply(flipped, ref, None), half.apply(model, ref, None), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(half.apply(model, ref, None)[..., :4], axis=-1), 1.0)
    # half of the correction: the position halfway
    np.testing.assert_allclose(half.apply(model, ref, None)[..., 4:], (model[..., 4:] + ref[..., 4:]) / 2)


def test_the_band_shrinks_the_corrections_it_is_unsure_of() -> None:
    pred = make_predictions([1])
    model, ref = pred.poses["model"], pred.poses["last_command"]
    std = np.zeros_like(model)
    std[:6] = 10.0  # the members disagree on the first six windows
    w = Deferral((1.0,) * H, (1.0,) * H).weights(model, ref, std)
    assert np.all(w[6:] == 1.0) and np.all(w[:6] < 0.1)


def test_the_deferral_is_chosen_on_the_validation_trials() -> None:
    pred = make_predictions([1, 2, 3, 4])
    # the model overshoots last_command's own error twofold: any share of its correction costs
    worse = pred.with_pose("model", pred.true + 2.0 * (pred.poses["last_command"] - pred.true))
    chosen = choose_deferral(worse)
    assert chosen.trust == (0.0,) * H  # defer entirely: last_command exactly
    np.testing.assert_array_equal(
        chosen.apply(worse.poses["model"], worse.poses["last_command"], worse.std), worse.poses["last_command"]
    )
    better = make_predictions([1, 2, 3, 4], model_noise=0.0)  # the model is the labels
    assert choose_deferral(better).trust == (1.0,) * H


def one_trial(model_error: np.ndarray, base_error: np.ndarray) -> Predictions:
    """One trial of W windows and H steps whose model and last_command are off the labels by the given (W, H)
    position errors (along x), in time order."""
    w, h = model_error.shape
    true = np.zeros((w, h, 7))
    true[..., 3] = 1.0  # the identity quaternion (x, y, z, w)
    model, base = true.copy(), true.copy()
    model[..., 4] += model_error
    base[..., 4] += base_error
    poses = {"model": model, "last_command": base}
    return Predictions(np.full(w, 7), np.arange(w), true, np.ones((w, h), dtype=bool), poses)


def test_the_gate_reads_the_trials_record_by_hand() -> None:
    # step 1 (H = 1): window t' is known from sample t' + 1 on; the model errs 1, 3, 1, 1 against 2, 2, 2, 2
    pred = one_trial(np.array([[1.0], [3.0], [1.0], [1.0]]), np.full((4, 1), 2.0))
    switch = OnlineGate((0.0,), (0,)).weights(pred)[:, 0]
    # t=0 nothing known: the model; t=1 ratio 1/2; t=2 (1 + 3) / 4 = 1; t=3 5/6
    np.testing.assert_array_equal(switch, [1.0, 1.0, 1.0, 1.0])
    pred = one_trial(np.array([[1.0], [5.0], [1.0], [1.0]]), np.full((4, 1), 2.0))
    soft = OnlineGate((0.5,), (0,)).weights(pred)[:, 0]
    # ratios: -, 0.5, 6/4 = 1.5, 7/6: shares 1, 1, 1 - 0.5 / 0.5 = 0, 1 - (1/6) / 0.5 = 2/3
    np.testing.assert_allclose(soft, [1.0, 1.0, 0.0, 2 / 3])
    warm = OnlineGate((0.5,), (2,)).weights(pred)[:, 0]  # two known windows before it may act
    np.testing.assert_allclose(warm, [1.0, 1.0, 0.0, 2 / 3])
    late = OnlineGate((0.5,), (3,)).weights(pred)[:, 0]
    np.testing.assert_allclose(late, [1.0, 1.0, 1.0, 2 / 3])
    # step 2 of the same windows is known a sample later: at t=2 only window 0's
    two = one_trial(np.array([[1.0, 1.0], [5.0, 5.0], [1.0, 1.0], [1.0, 1.0]]), np.full((4, 2), 2.0))
    np.testing.assert_allclose(OnlineGate((0.5, 0.5), (0, 0)).weights(two)[:, 1], [1.0, 1.0, 1.0, 0.0])


def test_the_gate_never_reads_a_command_not_yet_sent() -> None:
    rng = np.random.default_rng(0)
    pred = make_predictions([1, 2], per_trial=20, seed=4, model_noise=1.0)
    gate = OnlineGate((0.2,) * H, (0,) * H)
    before = gate.weights(pred)
    for t in (3, 9):
        later = pred.t[:, None] + np.arange(H) >= t  # (N, H): the labels f[t' + h] sent at t or after
        true = np.where(later[..., None], pred.true + rng.normal(size=pred.true.shape), pred.true)
        changed = Predictions(pred.trial, pred.t, true, pred.mask, pred.poses, pred.std)
        after = gate.weights(changed)
        np.testing.assert_array_equal(after[pred.t <= t], before[pred.t <= t])
        assert not np.array_equal(after, before)  # the windows after t do read them
    # the trials are apart: another trial's record does not reach this one's
    other = {k: np.where((pred.trial == 2)[:, None, None], v + 3.0, v) for k, v in pred.poses.items() if k == "model"}
    shifted = Predictions(pred.trial, pred.t, pred.true, pred.mask, {**pred.poses, **other}, pred.std)
    np.testing.assert_array_equal(gate.weights(shifted)[pred.trial == 1], before[pred.trial == 1])


def test_a_gate_on_a_losing_trial_falls_back_to_last_command_exactly() -> None:
    losing = one_trial(np.full((6, 2), 3.0), np.full((6, 2), 1.0))
    gated = OnlineGate((0.0, 0.0), (0, 0)).apply(losing)
    # step 1 of window 0 is known from t = 1 on, step 2 from t = 2 on: last_command exactly from then
    np.testing.assert_array_equal(gated[1:, 0], losing.poses["last_command"][1:, 0])
    np.testing.assert_array_equal(gated[2:, 1], losing.poses["last_command"][2:, 1])
    np.testing.assert_array_equal(gated[:1], losing.poses["model"][:1])  # nothing known yet: the model
    np.testing.assert_array_equal(gated[1, 1], losing.poses["model"][1, 1])
    winning = one_trial(np.full((6, 2), 1.0), np.full((6, 2), 3.0))
    np.testing.assert_array_equal(OnlineGate((0.0, 0.0), (0, 0)).apply(winning), winning.poses["model"])
    # chosen on validation trials where it loses: a gate that drops it; where it wins: one that keeps it
    lose_val = make_predictions([1, 2, 3], per_trial=30, seed=5, model_noise=2.0)
    assert np.all(
        choose_gate(lose_val).apply(lose_val)[lose_val.t >= 5] == lose_val.poses["last_command"][lose_val.t >= 5]
    )


# The report -----------------------------------------------------------------------------------------------


def test_the_report_from_the_folds_predictions(tmp_path: Path) -> None:
    trials = list(range(1, 10))
    cv = CrossValidation(config={}, encoder=None, trials=tuple(trials), folds=3, seed=0, val_trials=2, blank=False,
                         out=tmp_path, source="recipe.yaml")  # fmt: skip
    with pytest.raises(DatasetError, match=r"fold 0: .* is missing"):
        collect(cv)
    for k, held in enumerate(outer_folds(trials, 3, 0)):
        split = fold_split(trials, held, 2, 0, k)
        predictions_path(tmp_path, k, "model", "val").parent.mkdir(exist_ok=True)
        make_predictions(split["val_trials"], seed=10 + k).save(predictions_path(tmp_path, k, "model", "val"))
        make_predictions(held, seed=20 + k).save(predictions_path(tmp_path, k, "model", "test"))
    text = write_report(cv)
    pred = collect(cv).pred
    assert sorted(np.unique(pred.trial)) == trials  # every trial once, by its own fold
    _, sums, _ = trial_sums(pred, "model")
    _, ref, _ = trial_sums(pred, "last_command")
    assert f"{100 * change(sums, ref)[0]:+.1f}%" in text
    assert "| 1 | model |" in text and "| 3 | persistence |" in text
    lines = (tmp_path / "cv.csv").read_text().splitlines()
    # a pooled line per predictor and step, then each trial's of the models and last_command
    steps = len(cv_steps(H))
    # model, deferred, gated, adapted, adapted_offset, adapted_gated, adapted_offset_gated; the three baselines
    assert len(lines) == 1 + 10 * steps + 9 * 8 * steps
    assert "| 1 | gated |" in text and "gate width/warmup" in text
    assert (tmp_path / "cv_change_by_trial.png").stat().st_size > 1000
    assert (tmp_path / "cv_error_by_horizon.png").stat().st_size > 1000
    # with the blanked ablation: what the images add, the model against it on the same windows
    for k, held in enumerate(outer_folds(trials, 3, 0)):
        split = fold_split(trials, held, 2, 0, k)
        make_predictions(split["val_trials"], seed=30 + k).save(predictions_path(tmp_path, k, "blank", "val"))
        blank = make_predictions(held, seed=20 + k)  # the same windows and labels, another model
        blank.with_pose("model", blank.true + 0.5 * (blank.poses["model"] - blank.true)).save(
            predictions_path(tmp_path, k, "blank", "test")
        )
    with_blank = CrossValidation(**{**cv.__dict__, "blank": True})
    text = write_report(with_blank)
    pooled = collect(with_blank).pred
    _, model_sums, _ = trial_sums(pooled, "model")
    _, blank_sums, _ = trial_sums(pooled, "blank")
    assert f"| 1 | {100 * (model_sums[:, 0].sum() / blank_sums[:, 0].sum() - 1):+.1f}% |" in text
    assert "## What the images add" in text and "| 1 | blank |" in text
    # one fold alone: its held-out trials, and a fold that does not exist is named
    one = CrossValidation(**{**cv.__dict__, "only": (1,)})
    assert "folds 1 alone" in write_report(one)
    assert sorted(np.unique(collect(one).pred.trial)) == outer_folds(trials, 3, 0)[1]
    with pytest.raises(DatasetError, match=r"--only_folds \[3\]"):
        CrossValidation(**{**cv.__dict__, "only": (0, 3)}).held_out()
    write_report(cv)
    side_by_side = compare([tmp_path], steps=(1, 3))
    assert f"| {tmp_path.name} | model | {100 * change(sums, ref)[0]:+.1f}% (" in side_by_side
    assert f"| {tmp_path.name} | deferred |" in side_by_side
    with pytest.raises(DatasetError, match=r"cv\.csv is missing"):
        compare([tmp_path / "nothing"])


def test_the_forward_report_shows_the_drift_by_trial_index(tmp_path: Path) -> None:
    trials = list(range(1, 13))
    cv = CrossValidation(config={}, encoder=None, trials=tuple(trials), folds=2, seed=0, val_trials=2, blank=False,
                         out=tmp_path, source="recipe.yaml", scheme="forward", block=4, first=4)  # fmt: skip
    for k in cv.held_out():
        split = cv.split(k)
        predictions_path(tmp_path, k, "model", "val").parent.mkdir(exist_ok=True)
        make_predictions(split["val_trials"], seed=10 + k).save(predictions_path(tmp_path, k, "model", "val"))
        # the later block is harder: the model's error grows
        make_predictions(split["test_trials"], seed=20 + k, model_noise=0.3 + 0.5 * k).save(
            predictions_path(tmp_path, k, "model", "test")
        )
    text = write_report(cv)
    assert "Forward in time: trials 1-12" in text and "the latest 2 of those validate" in text
    pred = collect(cv).pred
    assert sorted(np.unique(pred.trial)) == list(range(5, 13))  # the first 4 trials are never scored
    trial, sums, _ = trial_sums(pred, "model")
    _, ref, _ = trial_sums(pred, "last_command")
    late = trial >= 9
    expected = sums[late, 0].sum() / ref[late, 0].sum() - 1.0
    assert f"| 9-12 | model | {100 * expected:+.1f}% (" in text
    assert "| 5-8 | adapted_offset_gated |" in text and "| 9-12 | gated |" in text
    assert (tmp_path / "cv_drift.png").stat().st_size > 1000
