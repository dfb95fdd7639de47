"""Short grasp videos as animated GIF, written with imageio's pillow plugin.

GIF rather than MP4: imageio writes it with Pillow alone, while MP4 needs the imageio-ffmpeg
package and its ~30 MB ffmpeg binary; a GIF also plays inline in report.md on any viewer.
Frames are downscaled and subsampled to keep the file small (a few hundred kB).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from tasks.exceptions import TaskError

__all__ = ["write_gif"]


def write_gif(
    frames: Sequence[np.ndarray],
    path: str | os.PathLike,
    *,
    fps: float = 10.0,
    max_width: int = 320,
    max_frames: int = 120,
) -> Path:
    """Write RGB frames [H, W, 3] uint8 as a looping GIF at `fps` frames per second.

    Frames wider than `max_width` are downscaled; more than `max_frames` are subsampled evenly.
    """
    import imageio.v3 as iio

    if not frames:
        raise TaskError("write_gif needs at least one frame")
    idx = np.linspace(0, len(frames) - 1, min(len(frames), max_frames)).round().astype(int)
    out = []
    for i in idx:
        f = np.asarray(frames[i])
        if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
            raise TaskError(f"frames must be [H, W, 3] uint8, got {f.shape} {f.dtype}")
        if f.shape[1] > max_width:
            h = round(f.shape[0] * max_width / f.shape[1])
            f = cv2.resize(f, (max_width, h), interpolation=cv2.INTER_AREA)
        out.append(f)
    path = Path(path)
    iio.imwrite(path, np.stack(out), extension=".gif", duration=1000.0 / fps, loop=0)
    return path
