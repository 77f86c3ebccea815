"""Decoding (decord and PyAV agree, exact random access) and observation sampling."""

from __future__ import annotations

import numpy as np
import pytest

from geoworld_cli.data.observations import (
    AnnotationPastEnd,
    ObservationSpec,
    observation_times,
    plan_observations,
    time_to_frame,
)
from geoworld_cli.data.types import Segment, Video
from geoworld_cli.data.video import (
    DecordReader,
    PyAVReader,
    VideoError,
    VideoInfo,
    decord_available,
    open_video,
    write_video,
)

needs_decord = pytest.mark.skipif(not decord_available(), reason="decord is not installed here")

N_FRAMES = 90


def numbered_frames(n: int, h: int = 48, w: int = 64, seed: int = 0):
    """Frames that carry their index i: two flat grey patches at 20 + 20·(i // 10) and
    20 + 20·(i mod 10) (robust to lossy coding), the right half noise (forces real coding)."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        f = np.empty((h, w, 3), np.uint8)
        f[: h // 2, : w // 2] = 20 + 20 * (i // 10)
        f[h // 2 :, : w // 2] = 20 + 20 * (i % 10)
        f[:, w // 2 :] = rng.integers(0, 256, (h, w - w // 2, 3), dtype=np.uint8)
        yield f


def frame_number(frame: np.ndarray) -> int:
    """Recover the index written by ``numbered_frames``."""
    h, w = frame.shape[:2]
    tens = frame[4 : h // 2 - 4, 4 : w // 2 - 4].astype(np.float64).mean()
    ones = frame[h // 2 + 4 : -4, 4 : w // 2 - 4].astype(np.float64).mean()
    return int(round((tens - 20) / 20)) * 10 + int(round((ones - 20) / 20))


@pytest.fixture(scope="module")
def h264(tmp_path_factory):
    # keyframe every 12 frames with B-frames (x264 default): random access must seek
    path = tmp_path_factory.mktemp("vid") / "clip.mp4"
    return write_video(path, numbered_frames(N_FRAMES), fps=30, options={"g": "12"})


@pytest.fixture(scope="module")
def av1(tmp_path_factory):
    path = tmp_path_factory.mktemp("vid") / "clip.mkv"
    frames = numbered_frames(24, h=64, w=64)
    return write_video(path, frames, fps=24, codec="libsvtav1", options={"preset": "12"})


def test_pyav_random_access_returns_the_right_frames(h264):
    r = PyAVReader(h264)
    assert r.info == VideoInfo(N_FRAMES, 30.0, 64, 48, "pyav")
    idx = [89, 0, 45, 44, 46, 12, 11, 13, 45, 3]  # out of order, repeats, across keyframes
    frames = r.get_batch(idx)
    assert frames.shape == (len(idx), 48, 64, 3) and frames.dtype == np.uint8
    assert [frame_number(f) for f in frames] == idx
    sequential = r.get_batch(np.arange(N_FRAMES))
    assert [frame_number(f) for f in sequential] == list(range(N_FRAMES))
    np.testing.assert_array_equal(frames, sequential[idx])
    r.close()


@needs_decord
def test_decord_and_pyav_return_identical_frames(h264):
    d, p = DecordReader(h264), PyAVReader(h264)
    assert (d.info.num_frames, d.info.fps, d.info.width, d.info.height) == (
        p.info.num_frames,
        p.info.fps,
        p.info.width,
        p.info.height,
    )
    rng = np.random.default_rng(1)
    for _ in range(3):
        idx = rng.integers(0, N_FRAMES, 16)
        np.testing.assert_array_equal(d.get_batch(idx), p.get_batch(idx))
    np.testing.assert_array_equal(d.get_batch(np.arange(N_FRAMES)), p.get_batch(np.arange(90)))


@needs_decord
def test_auto_uses_decord_and_falls_back_to_pyav_for_av1(h264, av1):
    assert open_video(h264).info.backend == "decord"
    with pytest.raises(VideoError, match="decord cannot open"):
        open_video(av1, "decord")
    r = open_video(av1, "auto")
    assert r.info.backend == "pyav" and r.info.num_frames == 24
    assert [frame_number(f) for f in r.get_batch([23, 0, 7])] == [23, 0, 7]


@needs_decord
def test_auto_gives_large_files_to_pyav(h264, monkeypatch):
    import geoworld_cli.data.video as video

    monkeypatch.setattr(video, "DECORD_MAX_FILE_BYTES", h264.stat().st_size - 1)
    r = open_video(h264, "auto")
    assert r.info.backend == "pyav"
    assert [frame_number(f) for f in r.get_batch([5, 60])] == [5, 60]
    monkeypatch.setattr(video, "DECORD_MAX_FILE_BYTES", h264.stat().st_size)
    assert open_video(h264, "auto").info.backend == "decord"


def test_auto_reads_frame_sizes_decord_cannot(tmp_path):
    # decord 0.6 fails on some frame sizes (48 px wide H.264: "size must exactly match");
    # whatever it does, auto must return exactly PyAV's frames
    path = write_video(tmp_path / "w48.mp4", numbered_frames(20, h=48, w=48), fps=10)
    idx = [19, 0, 7, 7]
    np.testing.assert_array_equal(open_video(path).get_batch(idx), PyAVReader(path).get_batch(idx))


def test_bad_files_raise_video_error(tmp_path, h264):
    with pytest.raises(VideoError, match="does not exist"):
        open_video(tmp_path / "nope.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 64)
    for backend in ("auto", "pyav"):
        with pytest.raises(VideoError, match="cannot open"):
            open_video(junk, backend)
    # moov at the front, last 30 % of the samples cut off: opens, but frames are missing
    fast = write_video(
        tmp_path / "fast.mp4",
        numbered_frames(60),
        container_options={"movflags": "+faststart"},
    )
    data = fast.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(VideoError, match="truncated"):
        open_video(cut, "pyav")
    with pytest.raises(VideoError):
        open_video(cut, "auto")
    with pytest.raises(IndexError):
        PyAVReader(h264).get_batch([N_FRAMES])


# ------------------------------------------------------------------------------- sampling
def test_time_to_frame_boundaries():
    # frame i covers [i/fps, (i+1)/fps): t = 1.0 s at 30 fps is the first instant of frame 30
    got = time_to_frame(np.array([0.0, 1 / 30 - 1e-4, 1.0, 0.1 * 3, 99.0, -1.0]), 30.0, 100)
    assert got.tolist() == [0, 0, 30, 9, 99, 0]


def test_clip_windows_hand_computed():
    spec = ObservationSpec("clip", frames=4, window=2.0)
    # pre of a step starting at 3 s: window [3, 5], sample centres 3.25, 3.75, 4.25, 4.75
    a, b, t = observation_times("pre", 3.0, 8.0, 10.0, spec, fps=10)
    assert (a, b) == (3.0, 5.0)
    np.testing.assert_allclose(t, [3.25, 3.75, 4.25, 4.75])
    # post of a step ending at 8 s: window [6, 8]
    a, b, t = observation_times("post", 3.0, 8.0, 10.0, spec, fps=10)
    assert (a, b) == (6.0, 8.0)
    np.testing.assert_allclose(t, [6.25, 6.75, 7.25, 7.75])
    # clamped into the video: pre at 9.5 s of a 10 s video -> [8, 10]; post at 0.5 s -> [0, 2]
    assert observation_times("pre", 9.5, 10.0, 10.0, spec, 10)[:2] == (8.0, 10.0)
    assert observation_times("post", 0.0, 0.5, 10.0, spec, 10)[:2] == (0.0, 2.0)
    # a video shorter than the window: the window is the whole video
    a, b, t = observation_times("pre", 0.2, 1.0, 1.5, spec, 10)
    assert (a, b) == (0.0, 1.5)
    np.testing.assert_allclose(t, [0.1875, 0.5625, 0.9375, 1.3125])


def test_image_mode_frames_at_the_boundary():
    one = ObservationSpec("image", frames=1, window=2.0)
    # pre: the frame at the start; post: the last frame before the end (at 10 fps: 0.05 s back)
    assert observation_times("pre", 3.0, 8.0, 10.0, one, 10)[2].tolist() == [3.0]
    np.testing.assert_allclose(observation_times("post", 3.0, 8.0, 10.0, one, 10)[2], [7.95])
    three = ObservationSpec("image", frames=3, window=2.0)  # t-1, t, t+1 (SCHEMA-style)
    np.testing.assert_allclose(observation_times("pre", 3.0, 8.0, 10.0, three, 10)[2], [2, 3, 4])
    # near the start the spread is shifted into the video
    np.testing.assert_allclose(observation_times("pre", 0.2, 8.0, 10.0, three, 10)[2], [0, 1, 2])


def test_plan_observations_indices_and_past_end():
    info = VideoInfo(num_frames=100, fps=10.0, width=8, height=8, backend="pyav")  # 10 s
    spec = ObservationSpec("clip", frames=2, window=1.0)
    video = Video("v", "t", [Segment(1, 0, 1.0, 4.0), Segment(2, 1, 6.0, 10.4)])
    obs = plan_observations(video, info, spec, end_tolerance=1.0)
    assert [(o.segment_index, o.kind) for o in obs] == [
        (0, "pre"),
        (0, "post"),
        (1, "pre"),
        (1, "post"),
    ]
    # pre of step 1: [1, 2] -> times 1.25, 1.75 -> frames 12, 17; post: [3, 4] -> 32, 37
    assert obs[0].frame_indices == (12, 17) and obs[1].frame_indices == (32, 37)
    # end 10.4 s is within the 1 s tolerance: clamped to 10 s -> [9, 10] -> frames 92, 97
    assert obs[3].frame_indices == (92, 97) and obs[3].t_end == 10.0
    late = Video("v", "t", [Segment(1, 0, 1.0, 2.0), Segment(3, 2, 10.0, 12.0)])
    with pytest.raises(AnnotationPastEnd, match="segment 1 .step 3. starts at 10 s"):
        plan_observations(late, info, spec)
    long_end = Video("v", "t", [Segment(1, 0, 8.0, 11.5)])
    with pytest.raises(AnnotationPastEnd, match="ends at 11.5 s"):
        plan_observations(long_end, info, spec, end_tolerance=1.0)


def test_observation_spec_rejects_bad_values():
    with pytest.raises(ValueError):
        ObservationSpec("clip", frames=0)
    with pytest.raises(ValueError):
        ObservationSpec("clip", window=0.0)
    with pytest.raises(ValueError):
        ObservationSpec("movie")  # type: ignore[arg-type]
