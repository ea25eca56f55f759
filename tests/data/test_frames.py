"""Tests of the frame cache on tiny generated videos (and a few frames of the real dataset when present)."""

import json
import os
import pickle
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import read_video

from dlfd_lightning.core import files
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.files import TEMP_MARKER, clean_stale_temps
from dlfd_lightning.data import frames, store
from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob, decode_frames
from dlfd_lightning.data.store import BUILD_LOCK, cache_key

WIDTH, HEIGHT, N_FRAMES = 64, 48, 30
STEP = 8  # colour step between frames: far above the codec's error of a few levels
REAL_ROOT = Path(__file__).resolve().parents[2].parent / "shared" / "d-lfd"


def frame_colour(i: int) -> tuple[int, int, int]:
    """The solid BGR colour of frame i: blue rises and red falls with the index, so each frame is unique."""
    return (i * STEP, 128, 255 - i * STEP)


def write_video(path: Path, n_frames: int = N_FRAMES, fourcc: str = "mp4v") -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*fourcc), 25, (WIDTH, HEIGHT))
    assert writer.isOpened(), f"this OpenCV build cannot write {fourcc}"
    for i in range(n_frames):
        writer.write(np.full((HEIGHT, WIDTH, 3), frame_colour(i), dtype=np.uint8))  # (H0, W0, 3) BGR
    writer.release()
    return path


def reference_frames(path: Path, indices: list[int], size: tuple[int, int], grey: bool) -> np.ndarray:
    """The plainest possible pipeline: read every frame, then pick, resize and convert."""
    decoded = read_video(path)
    out = []
    for i in indices:
        if grey:
            small = cv2.resize(cv2.cvtColor(decoded[i], cv2.COLOR_BGR2GRAY), size[::-1], interpolation=cv2.INTER_AREA)
            out.append(small[..., None])
        else:
            small = cv2.resize(decoded[i], size[::-1], interpolation=cv2.INTER_AREA)
            out.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
    return np.stack(out).transpose(0, 3, 1, 2)  # (K, C, H, W)


@pytest.fixture(scope="session")
def video_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("videos")
    for trial in ("1", "2"):
        (root / trial).mkdir()
        write_video(root / trial / "p1_left.mp4")
    return root


@pytest.fixture
def video(video_dir: Path, tmp_path: Path) -> Path:
    """A private copy, so a test may rewrite or touch it."""
    (tmp_path / "7").mkdir()
    return Path(shutil.copy(video_dir / "1" / "p1_left.mp4", tmp_path / "7" / "p1_left.mp4"))


SPEC = FrameSpec(image_size=(24, 32))


def no_decode(*args: object, **kwargs: object) -> np.ndarray:
    raise AssertionError("decoded although the entry should have been found")


# Decoding --------------------------------------------------------------------------------------------------


def _files(root: Path) -> list[Path]:
    """What a store's folder holds besides its build lock (which a build leaves, unlocked)."""
    return [p for p in root.iterdir() if p.name != BUILD_LOCK]


def test_decode_picks_the_requested_frames(video: Path) -> None:
    indices = [0, 3, 3, 4, 17, 29, 29]
    out = decode_frames(video, indices, FrameSpec(image_size=(HEIGHT, WIDTH)))
    assert out.shape == (len(indices), 3, HEIGHT, WIDTH) and out.dtype == np.uint8
    for row, i in enumerate(indices):
        blue, green, red = frame_colour(i)
        mean_rgb = out[row].reshape(3, -1).mean(axis=1)
        # RGB order: channel 0 is what OpenCV calls red
        np.testing.assert_allclose(mean_rgb, [red, green, blue], atol=STEP / 2)
    np.testing.assert_array_equal(out[1], out[2])  # repeated index, one decode copied


@pytest.mark.parametrize("grey", [False, True])
def test_decode_resizes_and_converts_like_the_plain_pipeline(video: Path, grey: bool) -> None:
    indices = [2, 2, 5, 11, 12, 20]
    spec = FrameSpec(image_size=(24, 32), grayscale=grey)
    out = decode_frames(video, np.array(indices), spec)
    assert out.shape == (len(indices), 1 if grey else 3, 24, 32) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, reference_frames(video, indices, (24, 32), grey))


def test_decode_accepts_any_order(video: Path) -> None:
    forward = decode_frames(video, [1, 5, 9], SPEC)
    backward = decode_frames(video, [9, 5, 1], SPEC)
    np.testing.assert_array_equal(backward, forward[::-1])


def test_decoder_threads_do_not_change_the_frames(video: Path) -> None:
    np.testing.assert_array_equal(
        decode_frames(video, [0, 10, 20], SPEC, decoder_threads=0), decode_frames(video, [0, 10, 20], SPEC)
    )


# Errors ----------------------------------------------------------------------------------------------------


def test_missing_video(tmp_path: Path) -> None:
    path = tmp_path / "9" / "p2_left.mp4"
    with pytest.raises(DatasetError, match=r"not found.*p2_left\.mp4"):
        decode_frames(path, [0], SPEC)
    with pytest.raises(DatasetError, match=r"not found.*p2_left\.mp4"):
        FrameCache(tmp_path / "cache", SPEC, progress=False).build([VideoJob(path, (0,))])


def test_unreadable_video(tmp_path: Path) -> None:
    path = tmp_path / "garbage.mp4"
    path.write_bytes(os.urandom(4096))
    with pytest.raises(DatasetError, match=r"cannot open.*garbage\.mp4"):
        FrameCache(tmp_path / "cache", SPEC, progress=False).open(VideoJob(path, (0,)))
    assert _files(tmp_path / "cache") == []


def test_short_video_says_how_many_frames(video: Path) -> None:
    with pytest.raises(DatasetError, match=rf"{video.name}.*decoded {N_FRAMES} frames.*needs {N_FRAMES + 5}"):
        decode_frames(video, [0, N_FRAMES + 4], SPEC)


def test_truncated_file(tmp_path: Path) -> None:
    # MJPG in AVI still opens when cut, so this reaches the frame count check (an MP4 cut in half loses its
    # index and fails to open, which test_unreadable_video covers).
    path = write_video(tmp_path / "cut.avi", fourcc="MJPG")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"cut\.avi.*(truncated|cannot open)"):
        decode_frames(path, [N_FRAMES - 1], SPEC)


@pytest.mark.parametrize(
    ("indices", "message"),
    [((), "non-empty"), ((3, -1), r"frame_indices\[1\] = -1 is negative"), ((0.5,), "integers")],
)
def test_bad_indices(video: Path, indices: tuple[int, ...], message: str) -> None:
    with pytest.raises(DatasetError, match=rf"p1_left.mp4.*{message}"):
        VideoJob(video, indices)
    with pytest.raises(DatasetError, match=rf"p1_left.mp4.*{message}"):
        decode_frames(video, indices, SPEC)


@pytest.mark.parametrize("size", [(0, 10), (10,), (10.0, 5), "ab", (True, 2)])
def test_bad_image_size(size: object) -> None:
    with pytest.raises(DatasetError, match="image_size"):
        FrameSpec(image_size=size)  # type: ignore[arg-type]


def test_image_size_from_a_list() -> None:
    assert FrameSpec(image_size=[24, 32]) == SPEC  # type: ignore[arg-type]


# Cache -----------------------------------------------------------------------------------------------------


def test_open_builds_then_hits(video: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache = FrameCache(tmp_path / "cache", SPEC, progress=False)
    job = VideoJob(video, (0, 4, 4, 8))
    first = cache.open(job)
    assert isinstance(first, np.memmap) and not first.flags.writeable
    assert first.shape == (4, 3, 24, 32) and first.dtype == np.uint8
    np.testing.assert_array_equal(first, decode_frames(video, job.frame_indices, SPEC))

    entry = cache.path_for(job)
    assert entry.parent == tmp_path / "cache" and entry.name.startswith("7_p1_left-")
    sidecar = json.loads(entry.with_suffix(".json").read_text())
    assert sidecar["shape"] == [4, 3, 24, 32] and sidecar["parts"]["source"]["path"] == str(video.resolve())
    assert entry.stem.endswith(cache_key(cache.key_parts(job))) and sidecar["dtype"] == "uint8"

    monkeypatch.setattr(frames, "decode_frames", no_decode)
    mtime = entry.stat().st_mtime_ns
    fresh = FrameCache(tmp_path / "cache", SPEC, progress=False)  # a new process would see the same files
    fresh.build([job])
    np.testing.assert_array_equal(fresh.open(job), first)
    assert entry.stat().st_mtime_ns == mtime


def test_changed_source_or_setting_makes_a_new_entry(video: Path, tmp_path: Path) -> None:
    job = VideoJob(video, (0, 1, 2))
    cache = FrameCache(tmp_path / "cache", SPEC, progress=False)
    original = cache.path_for(job)
    others = {
        cache.path_for(VideoJob(video, (0, 1, 3))),
        FrameCache(tmp_path / "cache", FrameSpec((24, 32), grayscale=True)).path_for(job),
        FrameCache(tmp_path / "cache", FrameSpec((24, 31))).path_for(job),
    }
    assert original not in others and len(others) == 3
    assert FrameCache(tmp_path / "elsewhere", SPEC).path_for(job).name == original.name

    stat = video.stat()
    os.utime(video, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    touched = cache.path_for(job)
    assert touched != original

    write_video(video, n_frames=N_FRAMES - 5)  # rewritten: new size and mtime, new content
    rewritten = cache.path_for(job)
    assert rewritten not in {original, touched}


def test_format_version_is_in_the_key(video: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    job = VideoJob(video, (0,))
    before = FrameCache(tmp_path, SPEC).path_for(job)
    monkeypatch.setattr(frames, "CACHE_FORMAT_VERSION", frames.CACHE_FORMAT_VERSION + 1)
    assert FrameCache(tmp_path, SPEC).path_for(job) != before


def test_cache_key_is_canonical() -> None:
    a = cache_key({"x": (1, 2), "y": {"b": 1, "a": Path("/p")}})
    b = cache_key({"y": {"a": "/p", "b": 1}, "x": np.array([1, 2])})
    assert a == b and len(a) == store.KEY_LENGTH
    assert cache_key({"x": [1, 2]}) != cache_key({"x": [2, 1]})
    with pytest.raises(TypeError, match="stable JSON"):
        cache_key({"x": object()})


def test_crash_mid_write_leaves_nothing(video: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "cache"
    job = VideoJob(video, (0, 1))
    temps: list[Path] = []

    real_decode = frames.decode_frames

    def crash_half_way(path, indices, spec, out):  # type: ignore[no-untyped-def]
        temps.append(Path(out.filename))
        real_decode(path, indices[:1], spec, out=out[:1])  # half the entry is on disk
        raise KeyboardInterrupt  # like a Ctrl-C or kill in the middle of the write

    with monkeypatch.context() as patch, pytest.raises(KeyboardInterrupt):
        patch.setattr(frames, "decode_frames", crash_half_way)
        FrameCache(root, SPEC, progress=False).build([job])

    assert len(temps) == 1 and TEMP_MARKER in temps[0].name and temps[0].parent == root
    assert _files(root) == []  # no entry, no sidecar, no temporary file

    cache = FrameCache(root, SPEC, progress=False)
    np.testing.assert_array_equal(cache.open(job), decode_frames(video, job.frame_indices, SPEC))


def test_killed_build_leftovers_are_ignored_then_cleaned(video: Path, tmp_path: Path) -> None:
    root = tmp_path / "cache"
    root.mkdir()
    cache = FrameCache(root, SPEC, progress=False)
    job = VideoJob(video, (3,))
    entry = cache.path_for(job)
    # what a SIGKILL leaves: a partial temporary file of this very entry, one old and one recent
    stale = entry.with_name(f"{entry.name}{TEMP_MARKER}999999-deadbeef")
    recent = entry.with_name(f"{entry.name}{TEMP_MARKER}999998-cafef00d")
    for leftover in (stale, recent):
        leftover.write_bytes(b"\x93NUMPY partial")
    old = time.time() - 2 * files.STALE_TEMP_AGE_S
    os.utime(stale, (old, old))

    np.testing.assert_array_equal(cache.open(job), decode_frames(video, [3], SPEC))
    assert not stale.exists()  # removed by the build
    assert recent.exists()  # may be another process's write in progress
    assert clean_stale_temps(root, max_age_s=0) == [recent]


def test_damaged_entry_is_reported(video: Path, tmp_path: Path) -> None:
    cache = FrameCache(tmp_path, SPEC, progress=False)
    job = VideoJob(video, (0, 1))
    entry = cache.path_for(job)
    np.save(entry, np.zeros((2, 1, 24, 32), np.uint8))  # wrong shape under the right name
    with pytest.raises(DatasetError, match=rf"{entry.name}.*expected uint8 \(2, 3, 24, 32\)"):
        cache.open(job)
    entry.write_bytes(b"not a numpy file")
    with pytest.raises(DatasetError, match=rf"{entry.name}.*damaged"):
        FrameCache(tmp_path, SPEC).open(job)


def test_parallel_build_equals_in_process(video_dir: Path, video: Path, tmp_path: Path) -> None:
    jobs = [
        VideoJob(video_dir / "1" / "p1_left.mp4", (0, 1, 1, 2)),
        VideoJob(video_dir / "2" / "p1_left.mp4", (5, 6, 7)),
        VideoJob(video, tuple(range(N_FRAMES))),
        VideoJob(video, (29,)),
    ]
    serial = FrameCache(tmp_path / "serial", SPEC, workers=0, progress=False)
    parallel = FrameCache(tmp_path / "parallel", SPEC, workers=2, progress=False)
    serial.build(jobs)
    parallel.build([*jobs, jobs[0]])  # a duplicate is built once
    for job in jobs:
        np.testing.assert_array_equal(parallel.open(job), serial.open(job))
        assert parallel.path_for(job).name == serial.path_for(job).name
    assert len(list((tmp_path / "parallel").glob("*.npy"))) == len(jobs)


def test_parallel_build_reports_a_worker_error(video: Path, tmp_path: Path) -> None:
    cache = FrameCache(tmp_path, SPEC, workers=2, progress=False)
    with pytest.raises(DatasetError, match=rf"{video.name}.*needs {N_FRAMES + 1}"):
        cache.build([VideoJob(video, (0,)), VideoJob(video, (N_FRAMES,))])
    assert not list(tmp_path.glob(f"*{TEMP_MARKER}*"))


def test_cache_pickles_without_its_memory_maps(video: Path, tmp_path: Path) -> None:
    cache = FrameCache(tmp_path, SPEC, workers=3, progress=False)
    job = VideoJob(video, (0, 2))
    expected = np.array(cache.open(job))
    clone = pickle.loads(pickle.dumps(cache))
    assert clone._opened == {} and clone.workers == 3 and clone.spec == SPEC
    np.testing.assert_array_equal(clone.open(job), expected)


def test_negative_workers() -> None:
    with pytest.raises(DatasetError, match="workers"):
        FrameCache("x", SPEC, workers=-1)


# Real data -------------------------------------------------------------------------------------------------


@pytest.mark.real_data
def test_real_video_frames() -> None:
    path = REAL_ROOT / "Data" / "1" / "p1_left.mp4"
    if not path.is_file():
        pytest.skip(f"the d-lfd dataset was not found at {REAL_ROOT} (expected {path})")
    indices = [0, 40, 40, 120]
    out = decode_frames(path, indices, FrameSpec(image_size=(122, 155)))
    assert out.shape == (4, 3, 122, 155) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, reference_frames(path, indices, (122, 155), grey=False))
    assert out.std() > 10  # a real image, not a blank frame
    assert not np.array_equal(out[0], out[3])
