"""H.264 mp4 files through PyAV: the codec browsers, GitHub and notebook previews play.

PyAV's wheel bundles FFmpeg with libx264 (and the AV1 decoders LeRobot's datasets need), so no
system FFmpeg is involved. Frames are RGB uint8 [H, W, 3]; the stream is yuv420p (the pixel
format players expect), which needs an even width and height. Frame k of a file is shown at
k / fps seconds, the timing LeRobot's video index relies on (vla_jax.data.lerobot).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from fractions import Fraction

import av
import numpy as np

CODEC = "libx264"
PIXEL_FORMAT = "yuv420p"
# x264's constant-quality factor: 0 lossless .. 51; 18 is visually lossless for camera frames.
CRF = 18


class Mp4Writer:
    """Appends RGB frames of one size to an H.264 mp4; use as a context manager.

        with Mp4Writer(path, fps=10, width=W, height=H) as video:
            video.write(frame)           # uint8 [H, W, 3]
    """

    def __init__(self, path: str | os.PathLike, fps: float, width: int, height: int, crf: int = CRF):
        if width % 2 or height % 2 or width <= 0 or height <= 0:
            raise ValueError(f"{os.fspath(path)}: field 'frame size': got {width}x{height}; expected an even, "
                             f"positive width and height ({PIXEL_FORMAT} H.264)")
        self.path, self.size, self.frames = os.fspath(path), (height, width), 0
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        # faststart puts the index first, so a browser starts playing before the whole file arrives
        self._container = av.open(self.path, "w", options={"movflags": "+faststart"})
        self._stream = self._container.add_stream(CODEC, rate=Fraction(fps).limit_denominator(1000))
        self._stream.width, self._stream.height, self._stream.pix_fmt = width, height, PIXEL_FORMAT
        self._stream.options = {"crf": str(crf)}

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != (*self.size, 3) or frame.dtype != np.uint8:
            raise ValueError(f"{self.path}: field 'frame': got {frame.dtype} {frame.shape}; expected uint8 "
                             f"[{self.size[0]}, {self.size[1]}, 3] like the video's first frame")
        picture = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        picture.pts = self.frames  # the encoder's time base is 1 / fps: frame k at k / fps seconds
        self._container.mux(self._stream.encode(picture))
        self.frames += 1

    def close(self) -> None:
        self._container.mux(self._stream.encode())  # flush the encoder's delayed frames
        self._container.close()

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_frames(path: str | os.PathLike) -> Iterator[tuple[float, np.ndarray]]:
    """(presentation time in seconds, RGB uint8 [H, W, 3]) for every frame of the file's first
    video stream, in presentation order; any codec FFmpeg decodes (H.264, AV1, ...)."""
    try:
        container = av.open(os.fspath(path))
    except (av.FFmpegError, OSError) as e:
        raise ValueError(f"{os.fspath(path)}: field '<file>': not a readable video ({e}); expected an mp4 file") from None
    with container:
        if not container.streams.video:
            raise ValueError(f"{os.fspath(path)}: field 'streams': no video stream; expected an mp4 with one")
        for frame in container.decode(video=0):
            yield float(frame.time), frame.to_ndarray(format="rgb24")
