"""LeRobot v3 video features decoded with PyAV (FFmpeg's libraries, ``pip install av``).

LeRobot v3 stores each camera as mp4 files ``videos/<feature>/chunk-XXX/file-YYY.mp4``
(``info.json``'s ``video_path``), several episodes per file one after another; ``meta/episodes``
gives each episode's file (``videos/<feature>/chunk_index``, ``.../file_index``) and its start
(``videos/<feature>/from_timestamp``). Frame ``t`` of an episode is the decoded frame whose
presentation time is nearest ``from_timestamp + t / fps`` (LeRobot's reader does the same, with a
tolerance); one further than half a frame period is refused by name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["available", "decode_video_feature"]

DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def available() -> bool:
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True


def _decode_file(path: Path, size: tuple[int, int] | None, what: str):
    import av

    times, frames = [], []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                times.append(float(frame.pts * stream.time_base))
                kw = {} if size is None else {"height": size[0], "width": size[1]}
                frames.append(frame.to_ndarray(format="rgb24", **kw))
    except FileNotFoundError as e:
        raise ValueError(f"{what}: video file {str(path)!r} is missing") from e
    except Exception as e:  # PyAV raises its own error types for damaged files
        raise ValueError(
            f"{what}: video file {str(path)!r} cannot be decoded ({type(e).__name__}: {e})"
        ) from e
    if not frames:
        raise ValueError(f"{what}: video file {str(path)!r} holds no frames")
    return np.asarray(times), np.stack(frames)


def decode_video_feature(
    root: Path,
    info: dict[str, Any],
    feature: str,
    episodes: dict[int, dict[str, Any]],
    ids: list[int],
    lengths: list[int],
    shape: tuple[int, ...],
    size: tuple[int, int] | None,
    where: str,
) -> list[np.ndarray]:
    """Each episode's frames of video ``feature``, (T_e, H, W, 3) uint8 (``size`` = (H, W) to
    resize while decoding). ``episodes``: the rows of ``meta/episodes`` by episode index."""
    fps = float(info["fps"])
    pattern = info.get("video_path") or DEFAULT_VIDEO_PATH
    cache: dict[Path, tuple[np.ndarray, np.ndarray]] = {}
    out = []
    col = f"videos/{feature}/"
    for e, length in zip(ids, lengths):
        row = episodes.get(e)
        what = f"{where}: feature {feature!r}, episode {e}"
        if row is None or row.get(col + "chunk_index") is None:
            raise ValueError(
                f"{what}: meta/episodes has no {col}chunk_index / file_index / from_timestamp "
                "(which video file holds the episode?)"
            )
        path = root / pattern.format(
            video_key=feature,
            chunk_index=int(row[col + "chunk_index"]),
            file_index=int(row[col + "file_index"]),
        )
        if path not in cache:
            cache[path] = _decode_file(path, size, f"{where}: feature {feature!r}")
        times, frames = cache[path]
        start = float(row.get(col + "from_timestamp") or 0.0)
        wanted = start + np.arange(length) / fps
        idx = np.clip(np.searchsorted(times, wanted), 1, len(times) - 1)
        idx = np.where(np.abs(times[idx - 1] - wanted) <= np.abs(times[idx] - wanted), idx - 1, idx)
        idx = np.where(len(times) == 1, 0, idx)
        miss = np.abs(times[idx] - wanted) > 0.5 / fps
        if miss.any():
            t = int(np.argmax(miss))
            raise ValueError(
                f"{what}, frame {t}: no frame of {str(path)!r} at {wanted[t]:.4f} s (nearest "
                f"{times[idx[t]]:.4f} s; the file holds {len(times)} frames): a truncated video?"
            )
        clip = frames[idx]
        want = tuple(shape) if size is None else (*size, 3)
        if clip.shape[1:] != want:
            raise ValueError(
                f"{what}: frames are {clip.shape[1:]}, meta/info.json declares {list(shape)}"
            )
        out.append(clip)
    return out
