"""VideoSource on real files through OpenCV: a lossless AVI, image folders, damaged input."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from sample_data import PYMUST

from daemon.drivers.video import VideoSource
from daemon.errors import SourceError

SAMPLES = PYMUST
N_FRAMES = json.loads((SAMPLES / "sample01_irregular" / "truth.json").read_text())["n_frames"]


@pytest.fixture(scope="module")
def sample() -> Path:
    path = SAMPLES / "sample01_irregular.avi"
    if not path.is_file():
        pytest.skip(f"shared sample data not found at {SAMPLES}")
    return path


@pytest.fixture(scope="module")
def originals(sample: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(sample))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img[:, :, 0].copy())
    cap.release()
    assert len(out) == N_FRAMES
    return out


def read_all(src: VideoSource, limit: int = 200) -> list:
    frames = []
    with pytest.raises(EOFError):
        for _ in range(limit):
            f = src.read(0.5)
            if f is not None:
                frames.append(f)
    return frames


def test_file_gives_every_frame_gray_and_exact(sample: Path, originals) -> None:
    src = VideoSource(sample, realtime=False)
    src.open()
    frames = read_all(src)
    src.close()
    assert [f.seq for f in frames] == list(range(N_FRAMES))
    for f, want in zip(frames, originals, strict=True):
        assert f.image.dtype == np.uint8 and f.image.shape == (480, 640)
        assert np.array_equal(f.image, want)
        assert "bad" not in f.meta
    png = cv2.imread(str(SAMPLES / "sample01_irregular" / "frame_0000.png"), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(frames[0].image, png)
    assert src.fps == 25.0


def test_real_time_paces_at_the_file_rate_and_loops(sample: Path) -> None:
    src = VideoSource(sample, realtime=True, loop=True)
    src.open()
    t0 = time.monotonic()
    frames = []
    while len(frames) < N_FRAMES + 5:
        f = src.read(0.1)
        if f is not None:
            frames.append(f)
    elapsed_s = time.monotonic() - t0
    src.close()
    # 33 frames at 25 fps cannot come sooner than 32 periods
    assert elapsed_s >= 32 / 25.0 - 0.02
    assert [f.seq for f in frames] == list(range(N_FRAMES + 5))
    assert [f.meta["index"] for f in frames[N_FRAMES - 1:N_FRAMES + 2]] == [N_FRAMES - 1, 0, 1]
    assert np.array_equal(frames[N_FRAMES].image, frames[0].image)


def test_read_timeout_returns_none_before_a_frame_is_due(sample: Path) -> None:
    # at 1 fps (not the file's 25), so that decoding frame 0 on a loaded machine cannot take
    # the reader past the next frame's due time
    src = VideoSource(sample, realtime=True, fps=1.0)
    src.open()
    assert src.read(0.5) is not None  # frame 0 is due at once
    assert src.read(0.001) is None  # frame 1 is due 1 s later
    src.close()


def test_a_damaged_chunk_gives_one_bad_frame_and_playback_goes_on(
    sample: Path, originals, tmp_path: Path
) -> None:
    data = bytearray(sample.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 20000] = b"\x55" * 20000
    damaged = tmp_path / "damaged.avi"
    damaged.write_bytes(bytes(data))
    src = VideoSource(damaged, realtime=False)
    src.open()
    frames = read_all(src)
    bad = [f for f in frames if "bad" in f.meta]
    assert len(bad) == 1
    assert "damaged.avi" in bad[0].meta["bad"] and "could not be decoded" in bad[0].meta["bad"]
    assert not bad[0].image.any() and bad[0].image.shape == (480, 640)
    good = [f for f in frames if "bad" not in f.meta]
    assert len(good) >= N_FRAMES - 3
    # before the damage every frame is exact; after it the decoder recovers (FFV1 may show
    # garbled frames until its next key frame, which no reader can tell): the end is exact
    before = [f for f in good if f.seq < bad[0].seq]
    assert len(before) == bad[0].seq
    assert all(np.array_equal(f.image, originals[f.seq]) for f in before)
    assert all(np.array_equal(f.image, o) for f, o in zip(good[-3:], originals[-3:], strict=True))


def test_truncated_file_ends_early_with_eof(sample: Path, tmp_path: Path) -> None:
    data = sample.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    src = VideoSource(cut, realtime=False)
    src.open()
    frames = read_all(src)
    assert 5 < len(frames) < N_FRAMES
    assert all("bad" not in f.meta for f in frames)


def test_image_folder_in_name_order_with_an_unreadable_image(originals, tmp_path: Path) -> None:
    for i in (3, 1, 0, 2, 4):  # written out of order: played in name order
        cv2.imwrite(str(tmp_path / f"img_{i:03d}.png"), originals[i])
    (tmp_path / "img_002.png").write_bytes(b"not a png at all")
    (tmp_path / "notes.txt").write_text("ignored")
    src = VideoSource(tmp_path, realtime=False)
    src.open()
    frames = read_all(src)
    assert len(frames) == 5
    assert frames[2].meta["bad"] == "img_002.png: cannot be decoded"
    for i in (0, 1, 3, 4):
        assert "bad" not in frames[i].meta and np.array_equal(frames[i].image, originals[i])


def test_image_folder_refuses_a_frame_of_another_size(originals, tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "a.png"), originals[0])
    cv2.imwrite(str(tmp_path / "b.png"), originals[1][:100, :100])
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(originals[2], cv2.COLOR_GRAY2BGR))
    src = VideoSource(tmp_path, realtime=False)
    src.open()
    a, b, c = read_all(src)
    assert "differs from the first image's 640x480" in b.meta["bad"]
    assert np.array_equal(c.image, originals[2])  # colour reduced to gray


def test_missing_or_unusable_paths_are_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match=r"nope\.avi: no such file or folder"):
        VideoSource(tmp_path / "nope.avi").open()
    with pytest.raises(SourceError, match=r"no image files"):
        VideoSource(tmp_path).open()
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"\0" * 1000)
    with pytest.raises(SourceError, match=r"junk\.avi: OpenCV cannot open it as a video"):
        VideoSource(junk).open()
    with pytest.raises(SourceError, match="not open"):
        VideoSource(junk).read(0.1)
