"""Time to draw the kinematics figures (limit: 10 s for 1000 frames).

Run: python benchmarks/plot_speed.py [--frames 1000]

Poses come from the synthetic generator (no tracking); the figure of one flight (the
paper's Fig. 13 layout) and the comparison of five flights (its Fig. 17) are each written
as PNG and PDF into a temporary folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from flytrack.analysis import TrackPoses, kinematics_from_poses
from flytrack.model import FlyShape
from flytrack.plot import compare_figure, flight_figure, write_figure
from flytrack.strokes import stroke_table
from flytrack.synth import make_trajectory


def flight(seed: int, frames: int, fps: float):
    traj = make_trajectory("voluntary", frames / fps, np.random.default_rng(seed))
    poses = TrackPoses(np.arange(frames), traj.poses(np.arange(frames) / fps), fps,
                       (0.0, 0.0, 1.0), FlyShape())
    kin = kinematics_from_poses(poses)
    return poses, kin, stroke_table(kin, fps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--fps", type=float, default=6000.0)
    args = ap.parse_args()
    print(f"{'figure':28s} {'frames':>7s} {'seconds':>8s}  limit 10 s")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        poses, kin, strokes = flight(1, args.frames, args.fps)
        t_kin = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_figure(flight_figure(kin, strokes, poses.state, poses.shape), Path(tmp) / "f13")
        t13 = time.perf_counter() - t0
        flights = [(str(s), *flight(s, args.frames, args.fps)[1:]) for s in range(2, 7)]
        t0 = time.perf_counter()
        fig, _ = compare_figure(flights)
        write_figure(fig, Path(tmp) / "f17")
        t17 = time.perf_counter() - t0
    print(f"{'kinematics + strokes':28s} {args.frames:7d} {t_kin:8.2f}")
    print(f"{'Fig. 13 layout, PNG + PDF':28s} {args.frames:7d} {t13:8.2f}  "
          f"{'met' if t13 < 10 else 'NOT met'}")
    print(f"{'Fig. 17, 5 flights, PNG+PDF':28s} {args.frames:7d} {t17:8.2f}  "
          f"{'met' if t17 < 10 else 'NOT met'}")


if __name__ == "__main__":
    main()
