"""Episode videos: the 2 x 2 tiling of the four views and an mp4 that OpenCV reads back."""

import cv2
import numpy as np
import pytest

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


def test_mp4_round_trip(tmp_path):
    frames = [tile_views(_views() // (1 + i)) for i in range(6)]
    path = write_mp4(tmp_path / "videos" / "episode.mp4", frames, fps=10.0)
    capture = cv2.VideoCapture(path)
    read = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        read.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    capture.release()
    assert len(read) == 6 and read[0].shape == frames[0].shape
    # lossy codec: flat colour tiles come back within a few grey levels
    for original, decoded in zip(frames, read):
        assert np.abs(decoded[5:30, 5:35].astype(int) - original[5:30, 5:35]).mean() < 8
    with pytest.raises(ValueError, match="no frames"):
        write_mp4(tmp_path / "empty.mp4", [], fps=10.0)
