"""``flytrack segment``: masks, a per-frame table and figures like the paper's Fig. 2.

The tracker calls :mod:`flytrack.segment` in memory; this module is for looking at what it
sees: ``masks.h5`` (per camera, frame, row, column: 0 background, 1 appendage, 2 body),
``segmentation.csv`` (threshold, pixel counts and status per frame and camera),
``overlay.png`` (Fig. 2B: body green, appendages yellow) and ``histogram.png`` (Fig. 2C:
one frame's fly pixels with the fitted mixture and its threshold; Fig. 2D: all frames).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .io import Recording, atomic_path, check_outputs, iter_frames
from .segment import Segmentation, SegmentConfig, make_segmenters

__all__ = ["SEGMENT_COLUMNS", "overlay_image", "run_segment"]

SEGMENT_COLUMNS = ("frame", "camera", "threshold", "n_foreground", "n_body", "n_appendage",
                   "body_mean", "appendage_mean", "noise", "status", "message")
OUTPUTS = ("masks.h5", "segmentation.csv", "overlay.png", "histogram.png")
_BINS = 128


def overlay_image(frame: np.ndarray, seg: Segmentation, max_value: float) -> np.ndarray:
    """Fig. 2B: the frame in gray with body pixels green and appendage pixels yellow (BGR)."""
    gray = np.clip(frame.astype(np.float32) / max_value * 255, 0, 255).astype(np.uint8)
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    lab = seg.labels()
    img[lab == 1] = (0, 220, 255)
    img[lab == 2] = (0, 200, 0)
    return img


@dataclass
class _Pool:
    """Histogram of fly transmissions pooled over frames, per camera."""

    counts: np.ndarray = field(default_factory=lambda: np.zeros(_BINS))

    def add(self, seg: Segmentation) -> None:
        if seg.transmission is None or not seg.foreground.any():
            return
        v = seg.transmission[seg.foreground]
        self.counts += np.bincount(np.clip((v * _BINS).astype(int), 0, _BINS - 1),
                                   minlength=_BINS)


def run_segment(rec: Recording, out: str | Path, *, frames: range | None = None,
                overlay_frame: int | None = None, config: SegmentConfig | None = None,
                overwrite: bool = False, progress=None) -> dict:
    """Segment a recording and write masks, table and figures into folder ``out``.

    Returns a summary: frames, cameras, counts of each status.
    """
    out = Path(out)
    check_outputs(out, OUTPUTS, overwrite=overwrite)
    frames = frames if frames is not None else range(rec.n_frames)
    overlay_frame = frames[len(frames) // 2] if overlay_frame is None else overlay_frame
    segs = make_segmenters(rec, config)
    names = rec.camera_names
    h, w = rec.frames[0].shape
    import h5py

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    pools = [_Pool() for _ in names]
    overlays, single = [None] * len(names), [None] * len(names)
    statuses: dict[str, int] = {}
    with atomic_path(out / "masks.h5") as tmp_h5:
        with h5py.File(tmp_h5, "w") as f:
            dsets = []
            for c, n in enumerate(names):
                hc, wc = rec.frames[c].shape
                d = f.create_dataset(n, (len(frames), hc, wc), np.uint8,
                                     chunks=(1, hc, wc), compression="lzf")
                d.attrs["labels"] = "0 background, 1 appendage, 2 body"
                dsets.append(d)
            f.attrs["frames"] = np.asarray(list(frames))
            for i, (k, imgs) in enumerate(iter_frames(rec, frames)):
                for c, (seg_c, img) in enumerate(zip(segs, imgs, strict=True)):
                    s = seg_c(img)
                    dsets[c][i] = s.labels()
                    statuses[s.status] = statuses.get(s.status, 0) + 1
                    pools[c].add(s)
                    mean = (s.mixture.mean if s.mixture is not None else (np.nan, np.nan))
                    rows.append((k, names[c], s.threshold, s.n_foreground, s.n_body,
                                 s.n_foreground - s.n_body, mean[0], mean[1], seg_c.noise,
                                 s.status, s.message))
                    if k == overlay_frame:
                        overlays[c] = overlay_image(img, s, rec.frames[c].max_value)
                        single[c] = s
                if progress is not None:
                    progress(1)
    with atomic_path(out / "segmentation.csv") as tmp:
        with tmp.open("w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(SEGMENT_COLUMNS)
            for r in rows:
                wr.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in r])
    if all(o is not None for o in overlays):
        sheet = np.hstack([cv2.copyMakeBorder(o, 2, 2, 2, 2, cv2.BORDER_CONSTANT,
                                              value=(255, 255, 255)) for o in overlays])
        with atomic_path(out / "overlay.png") as tmp:
            ok, buf = cv2.imencode(".png", sheet)
            tmp.write_bytes(buf.tobytes())
    _histogram_figure(out / "histogram.png", names, single, pools, overlay_frame)
    return {"frames": len(frames), "cameras": len(names), "statuses": statuses,
            "size": (w, h)}


def _histogram_figure(path: Path, names, single, pools, frame) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = (np.arange(_BINS) + 0.5) / _BINS
    fig, axes = plt.subplots(2, len(names), figsize=(3.2 * len(names), 5.4), squeeze=False)
    for c, name in enumerate(names):
        ax = axes[0, c]
        s = single[c]
        if s is not None and s.transmission is not None and s.foreground.any():
            v = s.transmission[s.foreground]
            ax.hist(v, bins=_BINS, range=(0, 1), density=True, color="0.6")
            if s.mixture is not None:
                ax.plot(x, s.mixture.density(x), color="k", lw=1.2, label="mixture")
            if np.isfinite(s.threshold):
                ax.axvline(s.threshold, color="tab:red", lw=1.2,
                           label=f"threshold {s.threshold:.2f}")
            ax.legend(fontsize=7, loc="upper right")
        ax.set_title(f"{name}, frame {frame}", fontsize=9)
        ax.set_xlabel("transmission (frame / background)", fontsize=8)
        ax.set_ylabel("density", fontsize=8)
        ax2 = axes[1, c]
        cnt = pools[c].counts
        ax2.bar(x, cnt / max(cnt.sum(), 1) * _BINS, width=1 / _BINS, color="0.4")
        ax2.set_title(f"{name}, all frames", fontsize=9)
        ax2.set_xlabel("transmission (frame / background)", fontsize=8)
        ax2.set_ylabel("density", fontsize=8)
        for a in (ax, ax2):
            a.set_xlim(0, 1)
            a.tick_params(labelsize=7)
    fig.suptitle("fly pixels: body (dark) and appendages (light)", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
