"""Frame sources on small generated videos and image folders."""

import tracemalloc

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from capture.sources import (
    FrameSourceError,
    ImageFolderSource,
    MultiCameraSource,
    VideoSource,
    natural_sort_key,
    open_source,
    video_problem,
)

W, H = 64, 48


def _frame(i):
    """Frame i: a flat grey level that survives lossy compression (10 levels apart)."""
    return np.full((H, W, 3), 20 + 10 * i, np.uint8)


def _level(img):
    return int(round((float(np.median(img)) - 20) / 10))


def _video(path, n, fourcc="MJPG"):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25.0, (W, H))
    assert w.isOpened()
    for i in range(n):
        w.write(_frame(i))
    w.release()
    return path


def _folder(path, n, pad=False):
    path.mkdir()
    for i in range(n):
        name = f"frame_{i:04d}.png" if pad else f"frame_{i}.png"
        cv2.imwrite(str(path / name), _frame(i))
    return path


def test_video_source_streams_all_frames_in_order(tmp_path):
    src = VideoSource(_video(tmp_path / "cam_a.avi", 12))
    assert len(src) == 12 and src.camera == "cam_a" and src.size == (W, H)
    assert [_level(f) for f in src] == list(range(12))
    assert [_level(f) for f in src.frames(5, 9)] == [5, 6, 7, 8]
    assert _level(src.read(11)) == 11
    fp = src.fingerprint()
    assert fp["size"] == (tmp_path / "cam_a.avi").stat().st_size and fp["n_frames"] == 12


def test_mp4_video_seeks_exactly(tmp_path):
    src = VideoSource(_video(tmp_path / "c.mp4", 20, "mp4v"))
    assert [_level(f) for f in src.frames(13, 16)] == [13, 14, 15]


def test_image_folder_natural_order(tmp_path):
    src = ImageFolderSource(_folder(tmp_path / "cam_b", 12))    # frame_2 before frame_10
    assert [p.name for p in src.files[:3]] == ["frame_0.png", "frame_1.png", "frame_2.png"]
    assert [_level(f) for f in src] == list(range(12))
    assert [_level(f) for f in src.frames(9, 12)] == [9, 10, 11]
    assert isinstance(open_source(tmp_path / "cam_b"), ImageFolderSource)


def test_image_folder_fingerprint_sees_a_frame_replaced_or_swapped(tmp_path):
    import os

    folder = _folder(tmp_path / "cam_b", 6)
    a, b = folder / "frame_2.png", folder / "frame_3.png"
    for k, f in enumerate(sorted(folder.iterdir())):                  # distinct times, 1 s apart
        os.utime(f, ns=(1_700_000_000 * 10**9 + k * 10**9,) * 2)
    before = ImageFolderSource(folder).fingerprint()
    assert ImageFolderSource(folder).fingerprint() == before                  # stable
    sa, sb = a.stat(), b.stat()
    # two frames swapped, each keeping the other's modification time: same total size, same
    # latest time, same names
    data_a, data_b = a.read_bytes(), b.read_bytes()
    a.write_bytes(data_b)
    b.write_bytes(data_a)
    os.utime(a, ns=(sb.st_atime_ns, sb.st_mtime_ns))
    os.utime(b, ns=(sa.st_atime_ns, sa.st_mtime_ns))
    after = ImageFolderSource(folder).fingerprint()
    assert (after["size"], after["mtime_ns"], after["n_frames"]) == (before["size"], before["mtime_ns"], 6)
    assert after != before


@given(st.lists(st.integers(0, 10_000), min_size=1, max_size=20, unique=True))
def test_natural_sort_orders_numbers_numerically(nums):
    names = [f"cam_{n}.png" for n in nums]
    assert sorted(names, key=natural_sort_key) == [f"cam_{n}.png" for n in sorted(nums)]


def test_multi_camera_synchronised_with_offsets(tmp_path):
    a = _video(tmp_path / "a.avi", 10)
    b = _folder(tmp_path / "b", 13)
    multi = MultiCameraSource({"a": a, "b": b}, offsets={"b": 3})
    assert multi.names == ["a", "b"] and len(multi) == 10
    got = [(_level(fa), _level(fb)) for fa, fb in multi]
    assert got == [(i, i + 3) for i in range(10)]
    assert [_level(f) for f in multi.camera_frames("b", 2, 4)] == [5, 6]


def test_mismatched_lengths_name_the_cameras(tmp_path):
    a = _video(tmp_path / "a.avi", 10)
    b = _folder(tmp_path / "b", 12)
    with pytest.raises(FrameSourceError, match=r"different numbers of frames.*'a': 10.*'b': 12"):
        MultiCameraSource({"a": a, "b": b})
    with pytest.warns(UserWarning, match="Using the first 10 frames"):
        multi = MultiCameraSource({"a": a, "b": b}, on_mismatch="truncate")
    assert len(multi) == 10


def test_bad_offsets(tmp_path):
    a = _folder(tmp_path / "a", 4)
    with pytest.raises(FrameSourceError, match="offset must be a whole number >= 0"):
        MultiCameraSource({"a": a}, offsets={"a": -1})
    with pytest.raises(FrameSourceError, match="unknown cameras"):
        MultiCameraSource({"a": a}, offsets={"z": 1})
    with pytest.raises(FrameSourceError, match="skips all 4 frames"):
        MultiCameraSource({"a": a}, offsets={"a": 4})


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(FrameSourceError, match=r"Camera 'cam9'.*does not exist"):
        open_source(tmp_path / "cam9.mp4")
    with pytest.raises(FrameSourceError, match=r"Camera 'x'.*video file .* does not exist"):
        VideoSource(tmp_path / "nothing.mp4", camera="x")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(FrameSourceError, match=r"Camera 'junk'.*(cannot open|no frames)"):
        VideoSource(junk)
    folder = _folder(tmp_path / "cam_c", 5)
    (folder / "frame_3.png").write_bytes(b"broken")
    src = ImageFolderSource(folder)
    with pytest.raises(FrameSourceError, match=r"Camera 'cam_c': could not read frame 3 \(frame_3.png\)"):
        list(src)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FrameSourceError, match="holds no images"):
        ImageFolderSource(tmp_path / "empty")
    with pytest.raises(FrameSourceError, match=r"frames 0..9 requested"):
        list(src.frames(0, 9))


def test_counting_frames_by_reading(tmp_path):
    src = VideoSource(_video(tmp_path / "n.avi", 9), count_frames=True)
    assert len(src) == 9 and len(list(src)) == 9


def test_truncated_video_names_the_frame(tmp_path):
    path = _video(tmp_path / "t.avi", 10)
    src = VideoSource(path, n_frames=14)       # claims more frames than the file holds
    with pytest.raises(FrameSourceError, match=r"Camera 't': could not read frame 10 of 14"):
        list(src)


def test_frame_size_change_in_a_folder(tmp_path):
    folder = _folder(tmp_path / "f", 3)
    cv2.imwrite(str(folder / "frame_1.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(FrameSourceError, match="frame 1 .* is 10x10"):
        list(ImageFolderSource(folder))


def test_streaming_memory_is_bounded(tmp_path):
    """Streaming 200 frames holds about one frame, not all of them."""
    path = tmp_path / "big.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (320, 240))
    frame = np.zeros((240, 320, 3), np.uint8)
    for i in range(200):
        frame[:] = i
        w.write(frame)
    w.release()
    src = VideoSource(path)
    tracemalloc.start()
    n = sum(1 for _ in src)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert n == 200
    assert peak < 10 * frame.nbytes            # all 200 frames would be 200 x 230 kB


# --------------------------------------------------------------------------- what went wrong


def _cut(path, fraction):
    """`path` truncated to `fraction` of its bytes (as an interrupted copy leaves it)."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    return path


def test_video_problem_reads_the_mp4_boxes(tmp_path):
    good = _video(tmp_path / "good.mp4", 20, "mp4v")
    assert video_problem(good) is None
    half = _cut(_video(tmp_path / "half.mp4", 20, "mp4v"), 0.5)
    said = video_problem(half)
    # OpenCV's mp4v writer puts the 'moov' index after the frames: half a file ends in 'mdat'
    assert "is incomplete" in said and "'mdat' box" in said and "no 'moov' box" in said, said
    assert "unfinished recording" in said
    assert video_problem(_cut(_video(tmp_path / "z.mp4", 3, "mp4v"), 0.0)).startswith("is empty")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(bytes(range(256)) * 8)
    assert "not an MP4 file" in video_problem(junk)
    assert video_problem(_video(tmp_path / "ok.avi", 3)) is None  # not ISO media: not judged


def test_truncated_mp4_is_named_and_ffmpeg_kept_off_stderr(tmp_path, capfd, caplog):
    half = _cut(_video(tmp_path / "cam_01.mp4", 20, "mp4v"), 0.5)
    with caplog.at_level("INFO", logger="markerlab.ffmpeg"):
        with pytest.raises(FrameSourceError, match=r"Camera 'cam_01': cannot open video file .*cam_01.mp4: "
                                                   r"the file is incomplete.*no 'moov' box"):
            VideoSource(half)
    assert "moov atom not found" not in capfd.readouterr().err
    assert any("moov atom not found" in r.getMessage() for r in caplog.records), caplog.records


def test_missing_image_file_is_named_with_its_index(tmp_path):
    a = _folder(tmp_path / "a", 20, pad=True)
    b = _folder(tmp_path / "b", 20, pad=True)
    (b / "frame_0010.png").unlink()
    assert ImageFolderSource(b).missing == ["frame_0010.png"]
    assert ImageFolderSource(a).missing == []
    with pytest.raises(FrameSourceError, match=r"'a': 20 .*'b': 19 \(.*missing file frame_0010.png "
                                               r"\(file index 10\)"):
        MultiCameraSource({"a": a, "b": b})


def test_expected_frame_count(tmp_path):
    a = _folder(tmp_path / "a", 6)
    v = _video(tmp_path / "v.avi", 6)
    with pytest.raises(FrameSourceError, match=r"Expected 9 frames from every camera: 'a': 6 .*frame "
                                               r"indices 6..8 are missing at the end"):
        MultiCameraSource({"a": a, "v": v}, n_frames=9)
    with pytest.warns(UserWarning, match="Using the first 4 frames"):
        assert len(MultiCameraSource({"a": a, "v": v}, n_frames=4, on_mismatch="truncate")) == 4
    multi = MultiCameraSource({"a": a, "v": v}, n_frames=6)
    assert len(multi) == 6 and multi.sizes == {"a": (W, H), "v": (W, H)}


def test_numbering_holes_count_in_the_folders_own_step(tmp_path):
    """Every other frame exported (000000, 000002, ...) has no hole; one of them missing has."""
    folder = tmp_path / "every_other"
    folder.mkdir()
    for i in range(0, 20, 2):
        cv2.imwrite(str(folder / f"{i:06d}.png"), _frame(i // 2))
    assert ImageFolderSource(folder).missing == []
    (folder / "000008.png").unlink()
    assert ImageFolderSource(folder).missing == ["000008.png"]
