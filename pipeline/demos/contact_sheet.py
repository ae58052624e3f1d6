"""A PNG contact sheet of one demo's frames from both cameras, displayed upright."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.demos.reader import Demo, DemoFile
from pipeline.demos.schema import IMAGE_KEYS


def upright(frame: np.ndarray, convention: str = "opengl") -> np.ndarray:
    """A frame as stored (OpenGL rows, bottom first) turned for display."""
    return frame[::-1] if convention == "opengl" else frame


def contact_sheet(demo_file: DemoFile, key: str, frames: int = 8) -> np.ndarray:
    """[2*H, frames*W, 3] uint8: agent-view on top, eye-in-hand below, at evenly spaced steps."""
    demo = demo_file.demo(key, obs_keys=IMAGE_KEYS)
    convention = str(demo_file.attrs.get("macros_image_convention", "opengl"))
    return demo_sheet(demo, frames, convention)


def demo_sheet(demo: Demo, frames: int = 8, convention: str = "opengl") -> np.ndarray:
    """The contact sheet of a demo already read (frames as the HDF5 files store them)."""
    t = len(demo)
    idx = np.unique(np.linspace(0, t - 1, num=min(frames, t)).round().astype(int))
    rows = [np.concatenate([upright(demo.obs[k][i], convention) for i in idx], axis=1) for k in IMAGE_KEYS]
    return np.concatenate(rows, axis=0)


def save_contact_sheet(demo_file: DemoFile, key: str, out: str | Path, frames: int = 8) -> Path:
    return save_sheet(contact_sheet(demo_file, key, frames), out)


def save_sheet(sheet: np.ndarray, out: str | Path) -> Path:
    """Write a contact sheet PNG atomically."""
    import imageio.v3 as iio

    from featurestore.persist import atomic_path

    out = Path(out)
    with atomic_path(out, suffix=".png") as tmp:
        iio.imwrite(tmp, sheet, extension=".png")
    return out
