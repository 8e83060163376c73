"""How well each predictor foresees real wings, from the truth's own history (no images).

Run: python benchmarks/prediction.py FLIGHTS [--every 1 2] [--flights exp099 ...]

FLIGHTS as for ``real_flights.py`` (``motion.csv`` per sub-folder). At every frame that
the track's own wingbeats can predict (``prior.OwnWingbeats``: once 6 ms of history are
in), the next state is predicted from the true motion before it by the shipped database
(the generator's motion), by constant velocity and by the flight's own wingbeats before,
and compared with the truth: the worse wing's error in stroke, deviation and rotation about
the span (psi), median / 90th percentile (deg), and the share of frames with psi more than
30 deg off. ``--every 2`` takes every second row of each flight: the same motion filmed at
half the frame rate.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flytrack.prior import OwnWingbeats, constant_velocity, default_database
from flytrack.synth import read_motion
from one_step import _cell, wing_errors
from real_flights import flight_folders


def errors(truth: np.ndarray, fps: float) -> dict[str, np.ndarray]:
    """Per predictor, rows (frames, 3) of the worse wing's stroke, deviation, psi error."""
    own, db = OwnWingbeats(fps), default_database()
    rows: dict[str, list] = {"database": [], "constant velocity": [], "own wingbeats": []}
    for k in range(own.min, len(truth)):
        if not np.isfinite(truth[k - db.m:k + 1]).all():
            continue
        x = own.predict(truth[:k])
        if x is None:
            continue
        db.reset()
        rows["own wingbeats"].append(wing_errors(x, truth[k]))
        rows["database"].append(wing_errors(db.predict(truth[k - db.m:k])[0], truth[k]))
        rows["constant velocity"].append(
            wing_errors(constant_velocity(truth[k - 2], truth[k - 1]), truth[k]))
    return {n: np.array(r).reshape(-1, 3) for n, r in rows.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", help="folder of flights (motion.csv per sub-folder)")
    ap.add_argument("--every", type=int, nargs="+", default=[1, 2],
                    help="every N-th frame of the motion (default: 1 and 2)")
    ap.add_argument("--flights", nargs="+", default=None, help="names of sub-folders")
    args = ap.parse_args()
    if any(e < 1 for e in args.every):
        raise SystemExit(f"prediction.py: --every: expected whole numbers of at least 1, "
                         f"got {args.every}")
    flights = flight_folders(Path(args.folder), args.flights)
    print("| flight | frames/s | prediction | frames | stroke | deviation | psi | psi > 30 |")
    print("|---|---|---|---|---|---|---|---|")
    for every in args.every:
        for flight in flights:
            table = read_motion(flight / "motion.csv")
            fps = table.fps / every
            for name, a in errors(table.table[::every], fps).items():
                if not len(a):
                    continue
                print(f"| {flight.name} | {fps:.0f} | {name} | {len(a)} | {_cell(a[:, 0])} | "
                      f"{_cell(a[:, 1])} | {_cell(a[:, 2])} | "
                      f"{100 * np.mean(a[:, 2] > 30):.0f} % |", flush=True)
    print("cells: the worse wing's error, median / 90th percentile (deg); psi: the rotation "
          "about the span")


if __name__ == "__main__":
    main()
