"""Segmentation against the truth masks of synthetic recordings, and its speed.

Run: python benchmarks/segmentation.py [--frames N] [--seeds S ...] [--estimate-background]

For each scenario and seed: foreground IoU and body IoU (median over frames and cameras,
and the worst frame while the fly is fully in view), leg pixels in the body mask (% of body
pixels), pipette pixels segmented as foreground, and statuses. Then the speed on frames
already in memory (camera-frames per second at the recording's size).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import h5py
import numpy as np

from flytrack.io import load_recording
from flytrack.segment import SegmentConfig, make_segmenters
from flytrack.synth import LABEL_BITS, SynthConfig, synthesize


def iou(a, b):
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else np.nan


def evaluate(rec_dir: Path, estimate_background: bool) -> dict:
    rec = load_recording(rec_dir)
    if estimate_background:
        rec.background_files = [None] * len(rec.cameras)
    segs = make_segmenters(rec, SegmentConfig())
    fg_iou, body_iou, worst_in_view, legs_fp, pip_fp, statuses = [], [], [], [], 0, {}
    body_px = 0
    with h5py.File(rec_dir / "truth_masks.h5") as f:
        for c, cam in enumerate(rec.cameras):
            pipette = f[f"pipette/{cam.name}"][()] > 0
            truth_all = f[cam.name]
            for k in range(rec.n_frames):
                lab = truth_all[k]
                s = segs[c](rec.frames[c][k])
                statuses[s.status] = statuses.get(s.status, 0) + 1
                fg, body = s.full("foreground"), s.full("body")
                t_fg = lab > 0
                t_body = (lab & LABEL_BITS["body"]) > 0
                t_legs = ((lab & LABEL_BITS["legs"]) > 0) & ~t_body
                a, b = iou(fg, t_fg), iou(body, t_body)
                fg_iou.append(a)
                body_iou.append(b)
                border = np.concatenate([t_fg[0], t_fg[-1], t_fg[:, 0], t_fg[:, -1]])
                if t_fg.any() and not border.any():
                    worst_in_view.append(min(a, b))
                legs_fp.append(np.count_nonzero(body & t_legs))
                body_px += np.count_nonzero(body)
                near_fly = cv2.dilate(t_fg.view(np.uint8), np.ones((5, 5), np.uint8)) > 0
                pip_fp += np.count_nonzero(fg & pipette & ~near_fly)
    return {
        "fg_median": np.nanmedian(fg_iou), "body_median": np.nanmedian(body_iou),
        "worst_in_view": np.min(worst_in_view) if worst_in_view else np.nan,
        "legs_in_body_pct": 100 * np.sum(legs_fp) / max(body_px, 1),
        "pipette_fg_px": pip_fp, "statuses": statuses,
    }


def speed(rec_dir: Path, repeats: int = 3) -> float:
    rec = load_recording(rec_dir)
    segs = make_segmenters(rec)
    frames = [[rec.frames[c][k] for k in range(rec.n_frames)] for c in range(len(rec.cameras))]
    for c, s in enumerate(segs):  # warm up (noise estimate, first mixture)
        s(frames[c][0])
    t0 = time.perf_counter()
    n = 0
    for _ in range(repeats):
        for k in range(rec.n_frames):
            for c, s in enumerate(segs):
                s(frames[c][k])
                n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seeds", type=int, nargs="+", default=[9101, 9102])
    ap.add_argument("--estimate-background", action="store_true",
                    help="ignore the recordings' background images and estimate them")
    args = ap.parse_args()
    source = "estimated" if args.estimate_background else "given"
    print(f"segmentation vs truth masks: {args.frames} frames, 3 cameras, 512 x 512, default "
          f"noise, blur and defocus; background {source}")
    print(f"{'scenario':10s} {'seed':>5s} {'fg IoU':>7s} {'body IoU':>9s} {'worst':>6s} "
          f"{'legs%body':>10s} {'pipette px':>11s}  statuses")
    with tempfile.TemporaryDirectory() as tmp:
        last = None
        for scenario in ("voluntary", "escape"):
            for seed in args.seeds:
                rec_dir = Path(tmp) / f"{scenario}{seed}"
                synthesize(rec_dir, SynthConfig(scenario=scenario, frames=args.frames, seed=seed))
                r = evaluate(rec_dir, args.estimate_background)
                print(f"{scenario:10s} {seed:5d} {r['fg_median']:7.3f} {r['body_median']:9.3f} "
                      f"{r['worst_in_view']:6.3f} {r['legs_in_body_pct']:10.2f} "
                      f"{r['pipette_fg_px']:11d}  {r['statuses']}")
                last = rec_dir
        cfps = speed(last)
    print(f"speed: {cfps:.0f} camera-frames/s (512 x 512, frames in memory, one core)")


if __name__ == "__main__":
    main()
