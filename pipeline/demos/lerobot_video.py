"""Frames of a LeRobot video feature: an mp4 file (AV1 as LeRobot writes it, H.264, ...) decoded with PyAV's
FFmpeg, and the frame at each requested timestamp picked out; and the codecs the export writes them with.

LeRobot finds a row's frame by its ``timestamp`` (plus, in v3.0 files holding several episodes, the episode's
``from_timestamp``), not by counting frames, so this does the same: each requested time gets the decoded frame
nearest to it, which must lie within half a frame period (else the video and the table disagree: an error
naming the file and the time).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.demos.reader import DemoFormatError


@dataclass(frozen=True)
class VideoCodec:
    """An FFmpeg encoder and its settings, and what LeRobot's ``info.json`` calls them (``video.codec``,
    ``video.pix_fmt``)."""

    encoder: str
    pix_fmt: str
    options: tuple[tuple[str, str], ...]
    name: str
    lossless: bool


#: ``--codec`` choices (``av1`` at LeRobot's own settings). x264's scene-cut key frames are off, so key frames
#: come exactly every ``gop`` frames.
VIDEO_CODECS = {
    "h264_lossless": VideoCodec("libx264rgb", "rgb24", (("crf", "0"), ("sc_threshold", "0")), "h264", True),
    "av1": VideoCodec("libsvtav1", "yuv420p", (("crf", "30"), ("preset", "8")), "av1", False),
}
#: LeRobot's key-frame interval: a training sample decodes from the key frame before it, so every other frame
#: is one and random access stays cheap.
DEFAULT_GOP = 2


def frames_at(path: Path, times: np.ndarray, fps: float, where: str) -> np.ndarray:
    """uint8 RGB frames [T, H, W, 3] of the video ``path`` at ``times`` (seconds from the file's start).

    Decoding starts at the key frame before the first time and stops after the last, so an episode's span of a
    v3.0 file holding many episodes is all that is decoded. ``where`` names the episode and feature in errors.
    """
    import av

    if not path.is_file():
        raise DemoFormatError(f"{path}: missing video file ({where})")
    if fps <= 0:
        raise DemoFormatError(f"{path}: fps must be > 0 to match frames to timestamps ({where}), got {fps}")
    tolerance = 0.5 / fps
    first, last = float(times.min()) - tolerance, float(times.max()) + tolerance
    stamps: list[float] = []
    frames: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DemoFormatError(f"{path}: no video stream ({where})")
            stream = container.streams.video[0]
            if first > 0 and stream.time_base is not None:
                container.seek(int(first / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.time is None or frame.time < first:
                    continue
                if frame.time > last:
                    break
                stamps.append(float(frame.time))
                frames.append(frame.to_ndarray(format="rgb24"))
    except av.error.FFmpegError as err:
        raise DemoFormatError(f"{path}: does not decode ({where}): {err}") from err
    if not frames:
        raise DemoFormatError(f"{path}: no frame between {first:.3f} s and {last:.3f} s ({where})")
    decoded = np.asarray(stamps)
    nearest = np.abs(decoded[None, :] - times[:, None]).argmin(axis=1)  # one episode's frames: small
    off = np.abs(decoded[nearest] - times) > tolerance
    if off.any():
        t = float(times[np.flatnonzero(off)[0]])
        raise DemoFormatError(
            f"{path}: no frame within {tolerance * 1000:.0f} ms of timestamp {t:.3f} s ({where}; the video "
            f"holds {len(decoded)} frames from {decoded.min():.3f} to {decoded.max():.3f} s)"
        )
    return np.stack([frames[i] for i in nearest])
