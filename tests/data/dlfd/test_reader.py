from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.dlfd.reader import (
    Trial,
    _ranges,
    align_quaternions,
    available_trials,
    check_trials,
    continuous_quaternions,
    cross_position,
    packaged_sync_offsets,
    read_calibration,
    read_dataset_sizes,
    read_sync_offsets,
    read_trial,
    resolve_sync,
    sync_frame_indices,
    video_info,
)

TINY_VIEWS = ("p1_left", "p2_left")  # the views of the tiny_root fixture


def _red_centroid(trial: Trial, view: str, sample: int, near: np.ndarray, box: int) -> np.ndarray:
    """Centroid (x, y in [-1, 1]) of the strongly red pixels of ``view`` at ``sample`` within ``box`` px of
    ``near`` (x, y in [-1, 1]); the decoded frame is the one the sync rule assigns to the sample."""
    cap = cv2.VideoCapture(str(trial.videos[view]))
    cap.set(cv2.CAP_PROP_POS_FRAMES, int(trial.frame_index[sample]))
    ok, frame = cap.read()
    assert ok
    height, width = frame.shape[:2]
    centre = (near + 1) / 2 * np.array([width, height])  # (2,) video px
    ys, xs = np.mgrid[0:height, 0:width]
    blue, green, red = (frame[..., i].astype(int) for i in range(3))
    red_enough = red - np.maximum(green, blue) > 100
    close = (np.abs(xs - centre[0]) <= box) & (np.abs(ys - centre[1]) <= box)
    mask = red_enough & close
    assert mask.sum() >= 5, f"no red cross within {box} px of g in {view} at sample {sample}"
    return np.array([xs[mask].mean() / width * 2 - 1, ys[mask].mean() / height * 2 - 1])


def _unit_quaternions_continuous(pose: np.ndarray) -> None:
    np.testing.assert_allclose(np.linalg.norm(pose[:, :4], axis=1), 1.0, atol=1e-9)
    assert (np.einsum("nk,nk->n", pose[1:, :4], pose[:-1, :4]) > 0).all()


# The real files ---------------------------------------------------------------------------------------


@pytest.mark.real_data
def test_real_trial_matches_the_documented_facts(real_root: Path) -> None:
    assert available_trials(real_root) == list(range(1, 51))
    trial = read_trial(real_root, 1, ["p1_left", "p2_right"])
    assert trial.num_samples == read_dataset_sizes(real_root)[0] == 160
    for pose in (trial.arm1_pose, trial.arm2_pose, trial.arm1_next, trial.arm2_next):
        _unit_quaternions_continuous(pose)
    # positions in mm, Arm 2 of trial 1 sits about 80 mm in y of its base (FORMAT.md quaternion CSV: m)
    assert 70 < trial.arm2_pose[0, 5] < 90
    # the rotation of f equals the rotation of d at every sample: only the position moves
    np.testing.assert_allclose(trial.arm2_next[:, :4], trial.arm2_pose[:, :4], atol=1e-6)
    # Arm 2 moves a few hundredths of a mm per sample, and f leads d by about one sample
    step = np.linalg.norm(np.diff(trial.arm2_pose[:, 4:], axis=0), axis=1).mean()
    assert 0.005 < step < 0.2
    lead = np.linalg.norm(trial.arm2_next[:-1, 4:] - trial.arm2_pose[1:, 4:], axis=1).mean()
    assert lead < np.linalg.norm(trial.arm2_next[:, 4:] - trial.arm2_pose[:, 4:], axis=1).mean()
    assert trial.cross_px.shape == (160, 6, 2) and trial.target_cam3.shape == (160, 3)
    # the sync rule: start 3.7 s at 25 fps, 249 frames
    assert trial.num_frames == 249 and trial.start_s == pytest.approx(3.7)
    assert trial.frame_index[0] == 92 and trial.frame_index[-1] == 248
    assert (np.diff(trial.frame_index) >= 0).all()


@pytest.mark.real_data
@pytest.mark.real_data
def test_real_cross_track_points_at_the_red_cross_of_each_view(real_root: Path) -> None:
    views = ("p1_left", "p1_right", "p2_left", "p2_right")
    trial = read_trial(real_root, 1, views)
    cross = cross_position(trial, views)  # (N, 4, 2)
    assert cross.shape == (trial.num_samples, 4, 2)
    for v, view in enumerate(views):
        found = _red_centroid(trial, view, 80, cross[80, v], box=12)
        np.testing.assert_allclose(found, cross[80, v], atol=0.03)  # within about 4 px


def test_real_calibration_and_offsets(real_root: Path) -> None:
    calib = read_calibration(real_root, ["p1_left", "p1_right", "p2_left"])
    assert calib.shape == (3, 24)
    y = scipy.io.loadmat(str(real_root / "Data" / "Eye2HandResult_R1_P1.mat"))["Y_"]
    np.testing.assert_allclose(calib[0, :9].reshape(3, 3), y[:3, :3], atol=1e-3)
    np.testing.assert_allclose(calib[0, 9:12], y[:3, 3], atol=1e-2)
    # the packaged copy of the published offsets agrees with the dataset's own file
    published = packaged_sync_offsets()
    assert read_sync_offsets(real_root / "sync_start_s.csv") == {k: published[k] for k in range(1, 61)}
    # the upstream release has no sync_start_s.csv: the packaged offsets give the same frames
    assert np.array_equal(
        read_trial(real_root, 7, ["p1_left"], sync="dlfd").frame_index,
        read_trial(real_root, 7, ["p1_left"]).frame_index,
    )


@pytest.mark.real_data
def test_real_missing_trial_and_view_are_named(real_root: Path) -> None:
    with pytest.raises(DatasetError, match=r"trials \[55\] are not in .*trials 1-50"):
        read_trial(real_root, 55)
    with pytest.raises(DatasetError, match=r"views \['p3_left'\] have no video .* 'p2_right'\]"):
        read_trial(real_root, 1, ["p1_left", "p3_left"])


# Generated files ----------------------------------------------------------------------------------------


def test_synthetic_trial_reads_like_the_real_one(tiny_root: Path) -> None:
    assert available_trials(tiny_root) == [1, 2, 3, 4, 5, 6]
    trial = read_trial(tiny_root, 2, TINY_VIEWS)
    assert trial.num_samples == read_dataset_sizes(tiny_root)[1]
    _unit_quaternions_continuous(trial.arm2_pose)
    np.testing.assert_allclose(trial.arm2_next[:, :4], trial.arm2_pose[:, :4], atol=1e-9)
    cap = cv2.VideoCapture(str(trial.videos["p1_left"]))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == trial.num_frames
    assert trial.num_frames - 3 <= trial.frame_index[-1] <= trial.num_frames - 1
    assert read_calibration(tiny_root, TINY_VIEWS).shape == (2, 24)


def test_synthetic_cross_track_is_where_the_red_cross_is_drawn(tiny_root: Path) -> None:
    trial = read_trial(tiny_root, 3, TINY_VIEWS)
    cross = cross_position(trial, TINY_VIEWS)
    assert (np.abs(cross) < 1).all()
    for sample in (0, trial.num_samples - 1):
        for v, view in enumerate(TINY_VIEWS):
            # the whole frame: the cross is the only red in the synthetic scene
            found = _red_centroid(trial, view, sample, cross[sample, v], box=400)
            np.testing.assert_allclose(found, cross[sample, v], atol=0.01)  # within about 1.5 px


def test_sync_rule_spreads_samples_to_the_end_of_the_video() -> None:
    idx = sync_frame_indices(num_samples=4, num_frames=12, fps=2.0, start_s=2.0)
    # duration 6 s, samples at 2, 3, 4, 5 s -> frames 4, 6, 8, 10
    assert idx.tolist() == [4, 6, 8, 10]
    assert sync_frame_indices(100, 100, 25.0, 0.0).tolist() == list(range(100))


def test_sync_sources(tiny_copy: Path) -> None:
    (tiny_copy / "sync_start_s.csv").unlink()
    with pytest.raises(DatasetError, match=r"no sync_start_s\.csv; pass sync='dlfd'"):
        read_trial(tiny_copy, 1, TINY_VIEWS)
    derived = read_trial(tiny_copy, 1, TINY_VIEWS, sync="derive")
    assert derived.frame_index[-1] == derived.num_frames - 1
    assert read_trial(tiny_copy, 1, TINY_VIEWS, sync={1: 0.5}).start_s == 0.5
    with pytest.raises(DatasetError, match="no entry for trial 1"):
        read_trial(tiny_copy, 1, TINY_VIEWS, sync={2: 0.5})


# Bad input: each names the file and what is wrong ---------------------------------------------------------


def _rewrite_cells(root: Path, trial: int, edit) -> Path:  # type: ignore[no-untyped-def]
    path = root / "Data" / str(trial) / "Data.mat"
    cells = scipy.io.loadmat(str(path))["Data"]
    scipy.io.savemat(str(path), {"Data": edit(cells)})
    return path


def test_missing_root() -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        available_trials("/nonexistent/d-lfd")


def test_nan_is_refused(tiny_copy: Path) -> None:
    def edit(cells: np.ndarray) -> np.ndarray:
        cells[0, 3][0, 3][0, 3] = np.nan
        return cells

    path = _rewrite_cells(tiny_copy, 1, edit)
    with pytest.raises(DatasetError, match=rf"{path}: field d of sample 4 holds NaN or inf"):
        read_trial(tiny_copy, 1)


def test_non_orthonormal_rotation_is_refused(tiny_copy: Path) -> None:
    def edit(cells: np.ndarray) -> np.ndarray:
        cells[0, 2][0, 5][0, 0] *= 1.5
        return cells

    _rewrite_cells(tiny_copy, 1, edit)
    with pytest.raises(DatasetError, match="field f of sample 3 is not a rotation"):
        read_trial(tiny_copy, 1)


def test_unexpected_mat_structure_is_refused(tiny_copy: Path) -> None:
    _rewrite_cells(tiny_copy, 2, lambda cells: np.zeros((3, 3)))
    with pytest.raises(DatasetError, match="expected a variable 'Data' that is a 1 x N cell array"):
        read_trial(tiny_copy, 2)

    def drop_field(cells: np.ndarray) -> np.ndarray:
        short = np.empty((1, 7), dtype=object)
        short[0, :] = cells[0, 0][0, :7]
        cells[0, 0] = short
        return cells

    _rewrite_cells(tiny_copy, 3, drop_field)
    with pytest.raises(DatasetError, match="sample 1 is not a 1 x 8 cell"):
        read_trial(tiny_copy, 3)

    def bad_shape(cells: np.ndarray) -> np.ndarray:
        cells[0, 1][0, 0] = np.zeros((5, 1))
        return cells

    _rewrite_cells(tiny_copy, 4, bad_shape)
    with pytest.raises(DatasetError, match=r"field a of sample 2 has shape \(5, 1\), expected \(6, 1\)"):
        read_trial(tiny_copy, 4)
    (tiny_copy / "Data" / "5" / "Data.mat").write_bytes(b"not a mat file")
    with pytest.raises(DatasetError, match="not a readable MATLAB 5 MAT file"):
        read_trial(tiny_copy, 5)


def test_sample_count_must_match_dataset_size(tiny_copy: Path) -> None:
    sizes = read_dataset_sizes(tiny_copy)
    sizes[0] += 1
    (tiny_copy / "Data" / "DatasetSize.csv").write_text(",".join(f"{s}.0" for s in sizes))
    with pytest.raises(DatasetError, match=f"but DatasetSize.csv says trial 1 has {sizes[0]}"):
        read_trial(tiny_copy, 1)


def test_inf_is_refused(tiny_copy: Path) -> None:
    def edit(cells: np.ndarray) -> np.ndarray:
        cells[0, 1][0, 1][2, 0] = -np.inf  # a joint of Arm 2 at sample 2
        return cells

    path = _rewrite_cells(tiny_copy, 1, edit)
    with pytest.raises(DatasetError, match=rf"{path}: field b of sample 2 holds NaN or inf"):
        read_trial(tiny_copy, 1)


def test_a_short_or_malformed_dataset_size_is_named(tiny_copy: Path) -> None:
    path = tiny_copy / "Data" / "DatasetSize.csv"
    sizes = read_dataset_sizes(tiny_copy)
    path.write_text(",".join(str(s) for s in sizes[:3]))  # trials 4-6 have no count
    read_trial(tiny_copy, 3)
    with pytest.raises(DatasetError, match=r"DatasetSize\.csv: lists the sample counts of 3 trials, but trial 4"):
        read_trial(tiny_copy, 4)
    path.write_text("160,abc,170")
    with pytest.raises(DatasetError, match=r"DatasetSize\.csv: expected one line of comma-separated sample counts"):
        read_dataset_sizes(tiny_copy)
    path.write_text("160,-3,170")
    with pytest.raises(DatasetError, match=r"sample counts must be positive integers"):
        read_dataset_sizes(tiny_copy)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda rows: rows.__setitem__((3, 4), np.nan), "holds NaN or inf"),
        (lambda rows: rows.__setitem__((0, 11), np.inf), "holds NaN or inf"),
        (lambda rows: rows[:11], "expected 12 rows x 12 values, found 11 x 12"),
        (lambda rows: rows[:, :10], "expected 12 rows x 12 values, found 12 x 10"),
        (lambda rows: rows.__setitem__((2, 0), 3.0), r"row 3 \(\[R row-major, t\]\) does not hold an orthonormal"),
        # a rotation off by 5%: beyond the CSV's rounding (1e-3), far from the gross corruption above
        (lambda rows: rows.__setitem__((2, 0), rows[2, 0] * 1.05), r"row 3 \(\[R row-major, t\]\) does not hold an"),
    ],
)
def test_bad_calibration_is_named(tiny_copy: Path, edit: object, message: str) -> None:
    path = tiny_copy / "Data" / "calibrationData.csv"
    rows = np.loadtxt(path, delimiter=",", ndmin=2)
    edited = edit(rows)  # type: ignore[operator]
    np.savetxt(path, rows if edited is None else edited, delimiter=",")
    with pytest.raises(DatasetError, match=rf"{path}: {message}"):
        read_calibration(tiny_copy, TINY_VIEWS)


def test_a_missing_calibration_file_is_named(tiny_copy: Path) -> None:
    path = tiny_copy / "Data" / "calibrationData.csv"
    path.unlink()
    with pytest.raises(DatasetError, match=rf"{path} is missing"):
        read_calibration(tiny_copy, TINY_VIEWS)


def _write_video(path: Path, frames: int, fps: float = 25.0) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (310, 244))
    for _ in range(frames):
        writer.write(np.zeros((244, 310, 3), np.uint8))
    writer.release()


def test_video_problems_are_named(tiny_copy: Path) -> None:
    folder = tiny_copy / "Data" / "1"
    frames = read_trial(tiny_copy, 1, TINY_VIEWS).num_frames
    _write_video(folder / "p2_left.mp4", frames - 3)
    with pytest.raises(DatasetError, match="unequal frame counts"):
        read_trial(tiny_copy, 1, TINY_VIEWS)
    _write_video(folder / "p1_left.mp4", 5)
    _write_video(folder / "p2_left.mp4", 5)
    with pytest.raises(DatasetError, match=r"p1_left.mp4: 5 frames at 25 fps leave"):
        read_trial(tiny_copy, 1, TINY_VIEWS)
    _write_video(folder / "p1_left.mp4", frames, fps=25.0)
    _write_video(folder / "p2_left.mp4", frames, fps=30.0)
    with pytest.raises(DatasetError, match=rf"{folder}: the views have unequal frame rates \[25\.0, 30\.0\]"):
        read_trial(tiny_copy, 1, TINY_VIEWS)
    (folder / "p1_left.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(DatasetError, match=r"p1_left\.mp4: OpenCV cannot open this video"):
        read_trial(tiny_copy, 1, TINY_VIEWS)


def test_unknown_view_name(tiny_root: Path) -> None:
    with pytest.raises(DatasetError, match="unknown camera views"):
        read_trial(tiny_root, 1, ["p9_left"])


# Every field, every message, every row ----------------------------------------------------------------


def test_every_field_of_a_trial_is_read_from_its_cell(tiny_root: Path) -> None:
    path = tiny_root / "Data" / "2" / "Data.mat"
    cells = scipy.io.loadmat(str(path))["Data"]
    n = cells.shape[1]

    def field(k: int) -> np.ndarray:
        return np.stack([np.asarray(cells[0, i][0, k], dtype=np.float64) for i in range(n)])

    trial = read_trial(tiny_root, 2)
    assert trial.number == 2 and trial.num_samples == n
    np.testing.assert_array_equal(trial.arm1_joints, field(0)[:, :, 0])
    np.testing.assert_array_equal(trial.arm2_joints, field(1)[:, :, 0])
    for k, pose in ((2, trial.arm1_pose), (3, trial.arm2_pose), (4, trial.arm1_next), (5, trial.arm2_next)):
        matrices = field(k)  # (N, 4, 4), translation in m
        np.testing.assert_allclose(pose[:, 4:], matrices[:, :3, 3] * 1000.0, atol=1e-9)
        np.testing.assert_allclose(Rotation.from_quat(pose[:, :4]).as_matrix(), matrices[:, :3, :3], atol=1e-9)
    np.testing.assert_array_equal(trial.cross_px, field(6)[:, :6])
    np.testing.assert_array_equal(trial.target_cam3, field(7)[:, 0, :])
    # without views there is no video: no frames, no offset, every sample on frame 0
    assert trial.videos == {} and trial.num_frames == 0 and trial.start_s == 0.0
    assert trial.frame_index.dtype == np.int64 and not trial.frame_index.any()


@pytest.mark.parametrize(("k", "name"), [(2, "c"), (3, "d"), (4, "e"), (5, "f")])
def test_a_bad_rotation_names_the_file_the_field_and_the_sample(tiny_copy: Path, k: int, name: str) -> None:
    def edit(cells: np.ndarray) -> np.ndarray:
        cells[0, 1][0, k][0, 0] *= 1.5
        return cells

    path = _rewrite_cells(tiny_copy, 1, edit)
    with pytest.raises(DatasetError, match=rf"^{path}: field {name} of sample 2 is not a rotation"):
        read_trial(tiny_copy, 1)


def test_extra_rows_of_g_are_dropped(tiny_copy: Path) -> None:
    before = read_trial(tiny_copy, 1).cross_px

    def edit(cells: np.ndarray) -> np.ndarray:
        g = np.asarray(cells[0, 0][0, 6], dtype=np.float64)
        cells[0, 0][0, 6] = np.vstack([g, g[-1:], g[-1:], g[-1:]])  # the release repeats rows up to 9
        return cells

    _rewrite_cells(tiny_copy, 1, edit)
    np.testing.assert_array_equal(read_trial(tiny_copy, 1).cross_px, before)


def test_every_view_gets_its_own_calibration_rows(tiny_copy: Path) -> None:
    # identity rotations and a translation that names its row, in both of the file's row layouts
    rows = np.zeros((12, 12))
    for r in range(12):
        t = np.array([r, r + 0.5, r + 0.25])
        if r % 2 == 0:
            rows[r] = np.concatenate([np.eye(3).ravel(), t])  # [R row-major, t]
        else:
            rows[r] = np.concatenate([np.eye(3), t[:, None]], axis=1).ravel()  # 3x4 [R|t] row-major
    path = tiny_copy / "Data" / "calibrationData.csv"
    np.savetxt(path, rows, delimiter=",")
    views = ["p1_left", "p1_right", "p2_left", "p2_right", "p3_left", "p3_right"]
    calibration = read_calibration(tiny_copy, views)  # (6, 24)
    for v, view in enumerate(views):
        row = v  # p1_left -> 0, p1_right -> 1, ...: R1 rows 0-5, then R2 rows 6-11
        for arm, offset in ((0, 0), (1, 12)):
            r = row + 6 * arm
            np.testing.assert_allclose(calibration[v, offset : offset + 9], np.eye(3).ravel(), err_msg=view)
            np.testing.assert_allclose(calibration[v, offset + 9 : offset + 12], [r, r + 0.5, r + 0.25], err_msg=view)
    path.write_text("1,2,3\n4,5\n")
    with pytest.raises(DatasetError, match=rf"^{path}: expected 12 rows of 12 comma-separated numbers"):
        read_calibration(tiny_copy, views)


def test_trial_ranges_are_spelled_compactly(tiny_root: Path) -> None:
    assert _ranges([1, 2, 3, 7]) == "trials 1-3, 7"
    assert _ranges([4]) == "trials 4" and _ranges([]) == "no trials"
    assert _ranges([1, 3, 4, 5, 9, 10]) == "trials 1, 3-5, 9-10"
    with pytest.raises(DatasetError, match=r"trials \[7, 9\] are not in .* \(it holds trials 1-6\)"):
        check_trials(tiny_root, [7, 9])


def test_quaternion_signs_follow_the_sequence_and_the_reference() -> None:
    q = Rotation.from_euler("z", np.array([[0], [10], [20], [30], [40]]), degrees=True).as_quat()  # (5, 4)
    flipped = q.copy()
    flipped[[1, 3]] *= -1  # the same rotations, written with the other sign
    np.testing.assert_allclose(continuous_quaternions(flipped), q)  # k = 1 and k = 3 flipped back
    np.testing.assert_allclose(continuous_quaternions(q), q)  # nothing to flip: untouched
    assert continuous_quaternions(q[:1]).tolist() == q[:1].tolist()
    assert (flipped[[1, 3]] < 0).any() and not np.shares_memory(continuous_quaternions(flipped), flipped)

    pose = np.concatenate([flipped, np.arange(15.0).reshape(5, 3)], axis=1)  # (5, 7)
    reference = np.concatenate([q, np.zeros((5, 3))], axis=1)
    aligned = align_quaternions(pose, reference)
    np.testing.assert_allclose(aligned[:, :4], q)  # into the reference's hemisphere, row by row
    np.testing.assert_array_equal(aligned[:, 4:], pose[:, 4:])  # the position is not touched
    np.testing.assert_array_equal(align_quaternions(reference, reference), reference)


def test_video_info_reads_the_container(tmp_path: Path) -> None:
    path = tmp_path / "p1_left.mp4"
    _write_video(path, 12, fps=30.0)
    assert video_info(path) == (12, 30.0, (244, 310))
    path.write_bytes(b"")
    with pytest.raises(DatasetError, match=rf"^{path}: OpenCV cannot open this video"):
        video_info(path)


def test_sync_dlfd_takes_the_published_offsets_and_auto_needs_the_csv(tiny_copy: Path) -> None:
    assert resolve_sync(tiny_copy, "dlfd") == packaged_sync_offsets()
    assert resolve_sync(tiny_copy, "derive") is None
    (tiny_copy / "sync_start_s.csv").unlink()
    with pytest.raises(DatasetError, match=rf"^'{tiny_copy}' has no sync_start_s\.csv; pass sync='dlfd'"):
        resolve_sync(tiny_copy, "auto")


def test_a_mat_file_without_a_1_by_n_data_cell_array_names_what_it_found(tiny_copy: Path) -> None:
    path = tiny_copy / "Data" / "1" / "Data.mat"
    scipy.io.savemat(str(path), {"Other": np.zeros(3)})
    with pytest.raises(
        DatasetError, match=rf"^{path}: expected a variable 'Data' that is a 1 x N cell array, found None"
    ):
        read_trial(tiny_copy, 1)
    cells = np.empty((2, 3), dtype=object)
    for index in np.ndindex(cells.shape):
        cells[index] = np.zeros(1)
    scipy.io.savemat(str(path), {"Data": cells})
    with pytest.raises(DatasetError, match=r"cell array, found \(2, 3\)"):
        read_trial(tiny_copy, 1)
    scipy.io.savemat(str(path), {"Data": np.zeros((1, 4))})  # 1 x N, but numbers, not cells
    with pytest.raises(DatasetError, match=r"cell array, found \(1, 4\)"):
        read_trial(tiny_copy, 1)


def test_layout_problems_name_the_folder(tmp_path: Path, tiny_root: Path) -> None:
    with pytest.raises(DatasetError, match=rf"^dataset root '{tmp_path / 'nowhere'}' does not exist; give the folder"):
        available_trials(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match=rf"^dataset root '{tmp_path}' has no Data/ folder"):
        available_trials(tmp_path)
    folder = tiny_root / "Data" / "1"
    with pytest.raises(
        DatasetError, match=rf"^views \['p3_left'\] have no video in '{folder}' \(it holds \['p1_left', 'p2_left'\]\)"
    ):
        read_trial(tiny_root, 1, ["p1_left", "p3_left"])
    with pytest.raises(DatasetError, match=r"^unknown camera view 'p9_left'; views are named \['p1_left'"):
        read_calibration(tiny_root, ["p9_left"])


def test_sync_csv_problems_name_the_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "offsets.csv"
    with pytest.raises(DatasetError, match=rf"^sync offsets file '{path}' does not exist"):
        read_sync_offsets(path)
    path.write_text("trial,offset\n1,0.5\n")
    with pytest.raises(DatasetError, match=rf"^{path}: expected a header 'trial,start_s'"):
        read_sync_offsets(path)
    path.write_text("trial,start_s\n1,0.5\n2,late\n")
    with pytest.raises(DatasetError, match=rf"^{path}, line 3: expected 'trial,start_s', got \['2', 'late'\]"):
        read_sync_offsets(path)
    path.write_text("trial,start_s\n1,0.5\n2,1.25\n")
    assert read_sync_offsets(path) == {1: 0.5, 2: 1.25}


def test_zero_counts_and_odd_calibration_rows_are_named(tiny_copy: Path) -> None:
    sizes = tiny_copy / "Data" / "DatasetSize.csv"
    sizes.write_text("160\n0\n170\n")  # one count per line is read too
    with pytest.raises(DatasetError, match=r"sample counts must be positive integers, got \[160\.0, 0\.0, 170\.0\]"):
        read_dataset_sizes(tiny_copy)
    path = tiny_copy / "Data" / "calibrationData.csv"
    rows = np.loadtxt(path, delimiter=",", ndmin=2)
    rows[3, 0] = 3.0  # an odd row (3x4 [R|t] row-major) whose rotation is not orthonormal
    np.savetxt(path, rows, delimiter=",")
    with pytest.raises(DatasetError, match=r"row 4 \(3x4 \[R\|t\] row-major\) does not hold an orthonormal rotation"):
        read_calibration(tiny_copy, TINY_VIEWS)
