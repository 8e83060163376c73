"""Pictures for people: contact sheets of a recording's views (the paper's Fig. 1B)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from .io import Recording, atomic_path

__all__ = ["contact_sheet", "write_contact_sheet"]


def contact_sheet(rec: Recording, frames: Sequence[int], *, tile: int = 256) -> np.ndarray:
    """One row per frame, one column per camera, each view ``tile`` px wide, uint8 gray."""
    rows = []
    for k in frames:
        tiles = []
        for c, cam in enumerate(rec.cameras):
            img = rec.frames[c][k].astype(np.float32) / rec.frames[c].max_value
            scale = tile / max(img.shape)
            small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            canvas = np.ones((tile, tile), np.float32)
            canvas[: small.shape[0], : small.shape[1]] = small
            view = (canvas * 255).astype(np.uint8)
            label = f"{cam.name}  frame {k}  {1e3 * k / rec.fps:.2f} ms"
            cv2.putText(view, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, 0, 1, cv2.LINE_AA)
            view[:, -1] = 255
            view[-1, :] = 255
            tiles.append(view)
        rows.append(np.hstack(tiles))
    return np.vstack(rows)


def write_contact_sheet(rec: Recording, frames: Sequence[int], path: str | Path, *,
                        tile: int = 256) -> Path:
    """Write :func:`contact_sheet` as a PNG (atomically) and return its path."""
    path = Path(path)
    img = contact_sheet(rec, frames, tile=tile)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp.with_suffix(".png")), img):
            raise OSError(f"{path}: could not write the contact sheet")
        tmp.with_suffix(".png").replace(tmp)
    return path
