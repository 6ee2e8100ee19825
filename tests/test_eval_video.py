"""Episode videos: the 2 x 2 tiling of the four views and an H.264 mp4 that PyAV and OpenCV read back."""

import av
import cv2
import numpy as np
import pytest

from vla_jax.data.mp4 import Mp4Writer, read_frames
from vla_jax.eval.video import CAPTION_PX, tile_views, write_mp4


def _views(h=32, w=40):
    colours = np.array([[200, 0, 0], [0, 200, 0], [0, 0, 200], [200, 200, 0]], np.uint8)
    return np.broadcast_to(colours[:, None, None], (4, h, w, 3)).copy()


def test_views_are_tiled_in_camera_order():
    frame = tile_views(_views(), caption="pick A world 0")
    assert frame.shape == (2 * 32 + CAPTION_PX, 80, 3) and frame.dtype == np.uint8
    # the bottom-right pixel of each tile is clear of its label: hand_left, hand_right / front, top
    np.testing.assert_array_equal(frame[31, 39], [200, 0, 0])
    np.testing.assert_array_equal(frame[31, 79], [0, 200, 0])
    np.testing.assert_array_equal(frame[63, 39], [0, 0, 200])
    np.testing.assert_array_equal(frame[63, 79], [200, 200, 0])
    assert frame[64:].max() > 0  # the caption was drawn
    with pytest.raises(ValueError, match=r"uint8 \[4, H, W, 3\]"):
        tile_views(_views()[:3])


def test_mp4_is_h264_and_round_trips(tmp_path):
    frames = [tile_views(_views() // (1 + i)) for i in range(6)]
    path = write_mp4(tmp_path / "videos" / "episode.mp4", frames, fps=10.0)
    with av.open(path) as container:  # what a browser needs: H.264 in yuv420p, in an mp4 container
        stream = container.streams.video[0]
        assert (stream.codec_context.name, stream.codec_context.pix_fmt) == ("h264", "yuv420p")
        assert "mp4" in container.format.name and stream.frames == 6
    read = list(read_frames(path))
    np.testing.assert_allclose([t for t, _ in read], np.arange(6) / 10.0, atol=1e-9)  # frame k at k / fps
    # lossy codec: flat colour tiles come back within a few grey levels
    for original, (_, decoded) in zip(frames, read):
        assert decoded.shape == original.shape
        assert np.abs(decoded[5:30, 5:35].astype(int) - original[5:30, 5:35]).mean() < 8
    # OpenCV's bundled FFmpeg decodes the same file
    capture = cv2.VideoCapture(path)
    ok, frame = capture.read()
    capture.release()
    assert ok and np.abs(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB).astype(int) - read[0][1]).max() <= 2
    with pytest.raises(ValueError, match="no frames"):
        write_mp4(tmp_path / "empty.mp4", [], fps=10.0)


def test_mp4_writer_names_a_bad_frame(tmp_path):
    with pytest.raises(ValueError, match=r"frame size.*33x32.*even"):
        Mp4Writer(tmp_path / "odd.mp4", 10, width=33, height=32)
    with Mp4Writer(tmp_path / "a.mp4", 10, width=32, height=32) as video:
        video.write(np.zeros((32, 32, 3), np.uint8))
        with pytest.raises(ValueError, match=r"uint8 \[32, 32, 3\]"):
            video.write(np.zeros((32, 30, 3), np.uint8))
    assert [t for t, _ in read_frames(tmp_path / "a.mp4")] == [0.0]  # the good frame was kept
    (tmp_path / "junk.mp4").write_bytes(b"not a video")
    with pytest.raises(ValueError, match="junk.mp4.*not a readable video"):
        list(read_frames(tmp_path / "junk.mp4"))
