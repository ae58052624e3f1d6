"""mp4 files written frame by frame with PyAV: the report's films and the LeRobot export's camera videos."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


class VideoWriter:
    """An mp4 file written frame by frame at ``fps``, frame ``n`` at time ``n / fps``, with FFmpeg's
    ``encoder`` in ``pix_fmt`` and its ``options``. The container is named, not guessed from the file name, so a
    temporary name (``featurestore.persist.atomic_path``) works."""

    def __init__(
        self,
        path: Path,
        fps: int,
        height: int,
        width: int,
        encoder: str = "libx264",
        pix_fmt: str = "yuv420p",
        options: dict[str, str] | None = None,
    ) -> None:
        import av

        self.container: Any = av.open(str(path), "w", format="mp4")
        self.stream = self.container.add_stream(encoder, rate=fps)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = pix_fmt
        self.stream.options = dict(options or {})
        self.frames = 0

    def write(self, frames: np.ndarray) -> None:
        """Append uint8 RGB frames [T, H, W, 3]."""
        import av

        for frame in frames:
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            video_frame.pts = self.frames
            self.frames += 1
            self.container.mux(self.stream.encode(video_frame))

    def close(self) -> None:
        """Flush the encoder and close the file."""
        self.container.mux(self.stream.encode())
        self.container.close()
