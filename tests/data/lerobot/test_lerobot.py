"""LeRobotDataset in and out: the LeRobot-written fixture read, the exporter's output read back, v2.1, the mapping,
bad input. Frames are compared after the frame cache's resize (61x78) as mean absolute grey-level differences."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
from lerobot_helpers import POSITION_MAPPING, position_dataset, to_v21

from dlfd_lightning.apps.lerobot.export import export_dlfd
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.dlfd.reader import KINEMATICS, Trial, read_trial
from dlfd_lightning.data.frames import FrameSpec, decode_frames, decode_frames_pyav, preprocess_frame
from dlfd_lightning.data.lerobot.reader import LeRobotFeatures, LeRobotSource
from dlfd_lightning.data.sources import open_source

VIEWS = ["p1_left", "p2_left"]
SPEC = FrameSpec(image_size=(61, 78))
# the exporter's h264 at crf 18, measured: 1.1-1.8 grey levels on the synthetic trials, 1.4 on real trials 1-3
EXPORT_TOLERANCE = 2.5
# LeRobot's own h264 at its crf 30 (the fixture), measured: 2.6
FIXTURE_TOLERANCE = 4.0


def _frames(source: LeRobotSource, trial: Trial, view: str) -> np.ndarray:
    job = source.jobs(trial, [view])[0]
    return decode_frames_pyav(job.path, job.frame_indices, SPEC).astype(np.int64)  # (N, 3, H, W)


def _offset_error(ours: np.ndarray, reference: np.ndarray, shift: int) -> float:
    """Mean absolute difference of ours[k + shift] and reference[k]."""
    n = len(ours) - abs(shift)
    a, b = (ours[shift:], reference[:n]) if shift >= 0 else (ours[:n], reference[-shift:])
    return float(np.abs(a - b).mean())


def _assert_frames_match(ours: np.ndarray, reference: np.ndarray, tolerance: float) -> None:
    assert ours.shape == reference.shape
    errors = {shift: _offset_error(ours, reference, shift) for shift in range(-2, 3)}
    # within the codec's error, and the frames a sample or two off are further away: an episode read from the
    # wrong first frame fails here even where neighbouring frames look alike
    assert errors[0] <= tolerance and min(errors, key=errors.__getitem__) == 0, errors


# the LeRobot-written fixture ------------------------------------------------------------------------------------
@pytest.mark.real_data
def test_the_lerobot_written_fixture_reads_as_the_dlfd_reader_reads_its_trials(
    lerobot_fixture: Path, real_root: Path
) -> None:
    source = LeRobotSource(lerobot_fixture)
    assert source.info.version == "v3.0" and source.trials() == [1, 2, 3] and source.views() == VIEWS
    for number in (1, 2, 3):
        ours, real = source.read(number, VIEWS), read_trial(real_root, number, VIEWS)
        for name in ("arm1_joints", "arm2_joints", "arm1_pose", "arm2_pose", "arm2_next"):
            # LeRobot stored float32: the values are the d-lfd reader's, rounded once
            np.testing.assert_array_equal(getattr(ours, name), getattr(real, name).astype(np.float32), err_msg=name)
        reference = decode_frames(real.videos["p2_left"], real.frame_index, SPEC).astype(np.int64)
        _assert_frames_match(_frames(source, ours, "p2_left"), reference, FIXTURE_TOLERANCE)
    # the fixture has no calibration: zeros, said in a warning
    assert not source.calibration(VIEWS).any()


def _structure(root: Path) -> tuple[list[str], list[str], list[str]]:
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    info = json.loads((root / "meta" / "info.json").read_text())
    columns = pq.read_schema(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").names
    return files, list(info), columns


def test_the_export_has_the_files_keys_and_columns_lerobot_writes(lerobot_fixture: Path, tiny_lerobot: Path) -> None:
    files, keys, columns = _structure(tiny_lerobot)
    their_files, their_keys, their_columns = _structure(lerobot_fixture)
    assert files == their_files and keys == their_keys
    # the same columns for the features both have; ours adds only the stats of the observation.meta.* features
    assert [c for c in columns if "observation.meta." not in c] == their_columns
    assert {c.split("/")[1] for c in columns if "observation.meta." in c} == {
        "observation.meta.trial",
        "observation.meta.arm1_command",
        "observation.meta.cross_px",
        "observation.meta.target_cam3",
        "observation.meta.calibration",
    }
    ours, theirs = (json.loads((r / "meta" / "info.json").read_text()) for r in (tiny_lerobot, lerobot_fixture))
    for key in ("observation.state", "action"):
        assert ours["features"][key]["names"] == theirs["features"][key]["names"]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert ours["features"][key] == theirs["features"][key]
    video = ours["features"]["observation.images.p1_left"]
    assert video["shape"] == theirs["features"]["observation.images.p1_left"]["shape"]
    assert video["info"].keys() == theirs["features"]["observation.images.p1_left"]["info"].keys()
    data = pq.read_schema(tiny_lerobot / "data" / "chunk-000" / "file-000.parquet")
    their_data = pq.read_schema(lerobot_fixture / "data" / "chunk-000" / "file-000.parquet")
    assert data.metadata.keys() == their_data.metadata.keys()  # the Hugging Face features LeRobot loads by
    tasks, their_tasks = (pq.read_table(r / "meta" / "tasks.parquet") for r in (tiny_lerobot, lerobot_fixture))
    assert tasks.schema == their_tasks.schema and tasks.to_pylist() == their_tasks.to_pylist()
    stats, their_stats = (json.loads((r / "meta" / "stats.json").read_text()) for r in (tiny_lerobot, lerobot_fixture))
    assert stats["action"].keys() == their_stats["action"].keys()
    assert np.shape(stats["observation.images.p1_left"]["mean"]) == (3, 1, 1)


# the exporter's output, read back -------------------------------------------------------------------------------
def test_export_then_read_gives_the_kinematics_bit_for_bit_and_the_frames_within_the_codec(
    tiny_root: Path, tiny_lerobot: Path
) -> None:
    source = open_source(tiny_lerobot)
    assert isinstance(source, LeRobotSource) and source.trials() == [1, 2, 3, 4, 5, 6]
    for number in source.trials():
        ours, original = source.read(number, VIEWS), read_trial(tiny_root, number, VIEWS)
        for name in KINEMATICS:
            np.testing.assert_array_equal(getattr(ours, name), getattr(original, name), err_msg=name)
        for view in VIEWS:
            reference = decode_frames(original.videos[view], original.frame_index, SPEC).astype(np.int64)
            _assert_frames_match(_frames(source, ours, view), reference, EXPORT_TOLERANCE)
    from dlfd_lightning.data.dlfd.layout import read_calibration

    np.testing.assert_array_equal(source.calibration(VIEWS[::-1]), read_calibration(tiny_root, VIEWS[::-1]))


def test_the_export_info_and_episodes_table_agree_with_the_frames(tiny_root: Path, tiny_lerobot: Path) -> None:
    info = json.loads((tiny_lerobot / "meta" / "info.json").read_text())
    episodes = pq.read_table(tiny_lerobot / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    data = pq.read_table(tiny_lerobot / "data" / "chunk-000" / "file-000.parquet")
    lengths = [read_trial(tiny_root, n).num_samples for n in range(1, 7)]
    assert [e["length"] for e in episodes] == lengths
    assert info["total_episodes"] == 6 and info["total_frames"] == sum(lengths) == data.num_rows
    assert info["splits"] == {"train": "0:6"} and info["codebase_version"] == "v3.0" and info["fps"] == 25
    starts = np.cumsum([0, *lengths])
    assert [e["dataset_from_index"] for e in episodes] == starts[:-1].tolist()
    assert [e["dataset_to_index"] for e in episodes] == starts[1:].tolist()
    assert data["index"].to_pylist() == list(range(sum(lengths)))
    for key in ("observation.images.p1_left", "observation.images.p2_left"):
        np.testing.assert_allclose([e[f"videos/{key}/from_timestamp"] for e in episodes], starts[:-1] / 25)
        np.testing.assert_allclose([e[f"videos/{key}/to_timestamp"] for e in episodes], starts[1:] / 25)
        with av.open(str(tiny_lerobot / "videos" / key / "chunk-000" / "file-000.mp4")) as container:
            stream = container.streams.video[0]
            assert sum(1 for _ in container.decode(stream)) == sum(lengths)
            assert stream.codec_context.name == "h264" and stream.format.name == "yuv420p"
    stats = json.loads((tiny_lerobot / "meta" / "stats.json").read_text())
    state = data["observation.state"].combine_chunks().flatten().to_numpy().reshape(-1, 26)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(stats["observation.state"]["max"], state.max(axis=0))
    assert stats["observation.state"]["count"] == [sum(lengths)]
    first = episodes[0]
    np.testing.assert_allclose(first["stats/observation.state/q50"], np.quantile(state[: lengths[0]], 0.5, axis=0))


def test_the_trial_numbers_travel_with_the_export(tiny_root: Path, tmp_path: Path) -> None:
    source = LeRobotSource(export_dlfd(tiny_root, tmp_path / "two", views=["p2_left"], trials=[5, 2], progress=False))
    assert source.trials() == [2, 5] and [e.index for e in source.episodes] == [0, 1]  # episodes in the order asked
    np.testing.assert_array_equal(source.read(2).arm2_next, read_trial(tiny_root, 2).arm2_next)
    np.testing.assert_array_equal(source.read(5).arm2_next, read_trial(tiny_root, 5).arm2_next)


def test_a_v21_layout_reads_as_its_v30_original(tiny_lerobot: Path, tmp_path: Path) -> None:
    v21 = LeRobotSource(to_v21(tiny_lerobot, tmp_path / "v21"))
    v30 = LeRobotSource(tiny_lerobot)
    assert v21.info.version == "v2.1" and v21.trials() == v30.trials() and v21.views() == v30.views()
    for number in (1, 4):
        a, b = v21.read(number, VIEWS), v30.read(number, VIEWS)
        for name in KINEMATICS:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert v21.jobs(a, VIEWS)[0].frame_indices[0] == 0  # one file per episode: from its first frame
        _assert_frames_match(_frames(v21, a, "p1_left"), _frames(v30, b, "p1_left"), EXPORT_TOLERANCE)


# the mapping --------------------------------------------------------------------------------------------------
def test_a_mapping_that_names_what_the_dataset_lacks_is_refused_with_the_key(tiny_lerobot: Path) -> None:
    with pytest.raises(DatasetError, match=r"has no feature 'observation\.joints'.*its features are"):
        LeRobotSource(tiny_lerobot, LeRobotFeatures(state="observation.joints"))
    bad = ("arm2.qx", "arm2.qy", "arm2.qz", "arm2.qw", "arm2.x_mm", "arm2.y_mm", "arm2.height")
    with pytest.raises(DatasetError, match=r"lerobot\.measured names \['arm2\.height'\].*'observation\.state'"):
        LeRobotSource(tiny_lerobot, LeRobotFeatures(measured=bad))
    with pytest.raises(DatasetError, match=r"'action' has 7 elements, but lerobot\.action_layout 'position'"):
        LeRobotSource(tiny_lerobot, LeRobotFeatures(action_layout="position", measured=("arm2.x_mm",) * 3))
    with pytest.raises(DatasetError, match=r"action_layout 'joints' is not one of \['pose', 'position'\]"):
        LeRobotFeatures(action_layout="joints")
    with pytest.raises(DatasetError, match=r"lerobot\.joints names 2 state elements; it takes 0 or 6"):
        LeRobotFeatures(joints=("a", "b"))
    with pytest.raises(DatasetError, match=r"views \['p3_left'\] are not video features.*\['p1_left', 'p2_left'\]"):
        LeRobotSource(tiny_lerobot).read(1, ["p3_left"])
    with pytest.raises(DatasetError, match=r"trials \[9\] are not in"):
        LeRobotSource(tiny_lerobot).read(9)


def test_a_position_action_is_a_pose_with_the_orientation_held(tmp_path: Path) -> None:
    root = position_dataset(tmp_path / "other")
    source = LeRobotSource(root, POSITION_MAPPING)
    trial = source.read(2, ["top"])
    state = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")["observation.state"]
    raw = state.combine_chunks().flatten().to_numpy().reshape(-1, 5)[12:]  # episode 1 is trial 2
    np.testing.assert_array_equal(trial.arm2_pose[:, 4:], raw[:, :3])
    np.testing.assert_array_equal(trial.arm2_pose[:, :4], np.tile([0.0, 0.0, 0.0, 1.0], (12, 1)))
    np.testing.assert_allclose(trial.arm2_next[:, 4:], raw[:, :3] + np.float32(0.1), rtol=1e-6)
    assert not trial.arm2_joints.any() and trial.arm1_pose.shape == (12, 7)
    assert source.jobs(trial, ["top"])[0].frame_indices == tuple(range(12, 24))


# bad input ----------------------------------------------------------------------------------------------------
def _copy(tiny_lerobot: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(tiny_lerobot, tmp_path / "copy"))


def test_a_missing_video_file_is_named(tiny_lerobot: Path, tmp_path: Path) -> None:
    root = _copy(tiny_lerobot, tmp_path)
    video = root / "videos" / "observation.images.p2_left" / "chunk-000" / "file-000.mp4"
    video.unlink()
    with pytest.raises(DatasetError, match=rf"video file not found: {video}.*view 'p2_left' of episode 0"):
        LeRobotSource(root).read(1, VIEWS)


def test_a_truncated_parquet_is_named(tiny_lerobot: Path, tmp_path: Path) -> None:
    root = _copy(tiny_lerobot, tmp_path)
    data = root / "data" / "chunk-000" / "file-000.parquet"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    with pytest.raises(DatasetError, match=rf"{data}: not a readable parquet file, truncated or damaged"):
        LeRobotSource(root).read(1)
    episodes = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    episodes.write_bytes(b"PAR1 not really")
    with pytest.raises(DatasetError, match=rf"{episodes}: not a readable parquet file"):
        LeRobotSource(root)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda info: info | {"codebase_version": "v2.0"},
            r"codebase_version 'v2\.0' is not read here.*'v3\.0', 'v2\.1'",
        ),
        (lambda info: {k: v for k, v in info.items() if k != "fps"}, r"lacks the key\(s\) \['fps'\]"),
        (
            lambda info: info | {"total_episodes": 7},
            r"total_episodes is 7, but the episodes listed are \[0, 1, 2, 3, 4, 5\]",
        ),
    ],
)
def test_a_bad_info_json_is_named_with_its_key(tiny_lerobot: Path, tmp_path: Path, edit: object, message: str) -> None:
    root = _copy(tiny_lerobot, tmp_path)
    path = root / "meta" / "info.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))  # type: ignore[operator]
    with pytest.raises(DatasetError, match=rf"{path}: {message}"):
        LeRobotSource(root)


def test_a_short_video_is_named(tiny_lerobot: Path, tmp_path: Path) -> None:
    source = LeRobotSource(tiny_lerobot)
    job = source.jobs(source.read(6, VIEWS), ["p1_left"])[0]
    with pytest.raises(DatasetError, match=r"truncated or too short: it ends at frame \d+, but frame \d+ is needed"):
        decode_frames_pyav(job.path, [*job.frame_indices, job.frame_indices[-1] + 5], SPEC)


def test_an_export_that_fails_leaves_nothing_and_refuses_an_existing_folder(tiny_copy: Path, tmp_path: Path) -> None:
    (tiny_copy / "Data" / "4" / "p2_left.mp4").unlink()
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=r"views \['p2_left'\] have no video"):
        export_dlfd(tiny_copy, out, views=VIEWS, progress=False)
    assert list(tmp_path.iterdir()) == [tiny_copy]  # no dataset, no staging folder
    out.mkdir()
    with pytest.raises(DatasetError, match=rf"{out} exists; give a new folder"):
        export_dlfd(tiny_copy, out, views=VIEWS, trials=[1], progress=False)


def test_the_documented_mapping_reads_a_position_dataset(tmp_path: Path) -> None:
    import re

    import yaml

    section = (Path(__file__).resolve().parents[3] / "docs" / "lerobot.md").read_text()
    block = re.search(r"\n\n((?:    .*\n)+)\n", section[section.index("    data:") - 2 :])
    assert block is not None
    config = yaml.safe_load("\n".join(line.removeprefix("    ") for line in block.group(1).splitlines()))
    mapping = LeRobotFeatures(**config["data"]["lerobot"])
    assert mapping == POSITION_MAPPING
    trial = LeRobotSource(position_dataset(tmp_path / "other"), mapping).read(1, config["data"]["source"]["views"])
    assert trial.num_samples == 12 and set(trial.videos) == {"top"}


LEROBOT_TOLERANCE_S = 1e-4
"""LeRobotDataset's default ``tolerance_s``: how far a decoded frame's time may lie from the row's timestamp."""


def _decoded_with_times(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Every frame of an mp4 in decode order, and its presentation time in seconds."""
    with av.open(str(path)) as container:
        decoded = [(float(f.time), f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
    return np.array([t for t, _ in decoded]), [rgb for _, rgb in decoded]


def test_every_row_decoded_by_its_timestamp_as_lerobot_does_is_the_frame_written(
    tiny_root: Path, tiny_lerobot: Path
) -> None:
    # LeRobot (v3.0) finds row r's frame at the episode's from_timestamp + r's timestamp, the nearest decoded
    # frame within tolerance_s; not by index. A timestamp column or from_timestamp off by a frame, or frame
    # times that drift, serve a neighbouring frame that index-based reading would not notice.
    info = json.loads((tiny_lerobot / "meta" / "info.json").read_text())
    episodes = pq.read_table(tiny_lerobot / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    data = pq.read_table(tiny_lerobot / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert len(episodes) == 6
    for view in VIEWS:
        key = f"observation.images.{view}"
        times, frames = _decoded_with_times(
            tiny_lerobot / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
        )
        for episode in episodes:
            rows = [i for i, e in enumerate(data["episode_index"]) if e == episode["episode_index"]]
            query = episode[f"videos/{key}/from_timestamp"] + np.array([data["timestamp"][i] for i in rows])
            distance = np.abs(times[None, :] - query[:, None])  # (rows, frames)
            nearest = distance.argmin(axis=1)
            assert distance[np.arange(len(rows)), nearest].max() < LEROBOT_TOLERANCE_S, episode["episode_index"]
            picked = np.stack([frames[k] for k in nearest])  # (N, H, W, 3) as LeRobot would serve them
            ours = np.zeros((len(picked), 3, *SPEC.image_size), dtype=np.uint8)
            for k, rgb in enumerate(picked):
                preprocess_frame(np.ascontiguousarray(rgb[:, :, ::-1]), SPEC, ours[k])  # as the cache resizes
            number = int(data["observation.meta.trial"][rows[0]])
            original = read_trial(tiny_root, number, VIEWS)
            reference = decode_frames(original.videos[view], original.frame_index, SPEC).astype(np.int64)
            _assert_frames_match(ours.astype(np.int64), reference, EXPORT_TOLERANCE)


def test_the_recipe_state_and_command_change_export_for_other_policies(tiny_root: Path, tmp_path: Path) -> None:
    from dlfd_lightning.apps.lerobot.export import COMMANDS_STATE
    from dlfd_lightning.data.state import robot_state

    out = export_dlfd(
        tiny_root, tmp_path / "recipe", views=["p1_left"], trials=[2, 4], image_size=(24, 32), state="commands",
        action="command_change", progress=False,
    )  # fmt: skip
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["shape"] == [28]
    assert info["features"]["observation.images.p1_left"]["shape"][:2] == [24, 32]
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    state, change = np.array(data["observation.state"]), np.array(data["action"])
    first = read_trial(tiny_root, 2)
    n = first.num_samples
    np.testing.assert_array_equal(state[:n], robot_state(first, COMMANDS_STATE))
    # the change summed onto the previous command is the command: a chunk of changes re-assembles the poses
    previous = np.vstack([first.arm2_pose[:1], first.arm2_next[:-1]])
    np.testing.assert_allclose(previous + change[:n], first.arm2_next, atol=1e-12)
    with av.open(str(out / "videos" / "observation.images.p1_left" / "chunk-000" / "file-000.mp4")) as container:
        assert (container.streams.video[0].height, container.streams.video[0].width) == (24, 32)
    with pytest.raises(DatasetError, match=r"arm2\.qx"):  # the package reads back its own layout only
        LeRobotSource(out)


def test_an_odd_or_unknown_export_setting_is_refused_before_anything_is_written(
    tiny_root: Path, tmp_path: Path
) -> None:
    for kwargs, message in (({"image_size": (25, 32)}, "even"), ({"state": "joints"}, "state must be one of")):
        with pytest.raises(DatasetError, match=message):  # the command line prints it in one line
            export_dlfd(tiny_root, tmp_path / "bad", trials=[1], progress=False, **kwargs)  # type: ignore[arg-type]
        assert not (tmp_path / "bad").exists()
