"""One frame at a time from the true history: how good are the prediction and the update?

Run: python benchmarks/one_step.py FLIGHTS [--seed 1] [--step 2] [--flights exp099 ...]

A tracker that loses a flight has compounded many frames; this isolates one. Each real
flight (FLIGHTS as for ``real_flights.py``: ``motion.csv`` and ``calibration.csv`` per
sub-folder) is drawn as an unlike fly like there, and at every ``step``-th frame the state
is predicted from the truth's own history, by the shipped motion database and by constant
velocity, then updated once on that frame's images with the tracker's defaults (the model's
size from the noisy clicks, as a track has it; the predicted covariance fixed at the process
noise plus 5 % of the initial one, the same for both predictions). Printed per flight and
predictor: the worse wing's error in stroke, deviation and rotation about the span (psi,
the angle of attack's own degree of freedom) before and after the update, median / 90th
percentile, the share of frames with psi more than 30 deg off, and the body's turn from the
truth after the update (median; a constant offset of the unlike body is part of it).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from flytrack.filter import process_noise, update
from flytrack.init import pose_from_landmarks, registration_model, triangulate_init_points
from flytrack.io import load_recording
from flytrack.kinematics import wing_angles
from flytrack.model import WING_SLICES, FlyShape, body_turn_deg
from flytrack.pipeline import segmented_frames
from flytrack.prior import constant_velocity, default_database, read_pose_csv
from flytrack.register import register
from flytrack.segment import make_segmenters
from flytrack.synth import synthesize
from flytrack.track import TrackConfig, _initial_covariance
from real_flights import flight_config, flight_folders


def _wrap(a):
    return (a + 180.0) % 360.0 - 180.0


def wing_errors(x: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(3,) the worse wing's |stroke|, |deviation| and |psi| error (deg) of state x."""
    e = [np.abs(_wrap(np.rad2deg(wing_angles(x[WING_SLICES[s]], s)
                                 - wing_angles(truth[WING_SLICES[s]], s))))
         for s in WING_SLICES]
    return np.max(e, axis=0)


def one_step(rec_dir: Path, step: int, cfg: TrackConfig) -> dict[str, np.ndarray]:
    """Per predictor: rows (frames, 7) of prediction errors (3), update errors (3) and the
    body's turn after the update."""
    rec = load_recording(rec_dir)
    truth = read_pose_csv(rec_dir / "truth.csv")
    X = triangulate_init_points(rec.cameras, rec.init_points, source="init points")
    _, shape = pose_from_landmarks(X, FlyShape())
    model = registration_model(shape)
    prior = default_database()
    P = _initial_covariance(cfg) * 0.05 + process_noise(cfg.filter, 1.0 / rec.fps)
    rows: dict[str, list] = {"database": [], "constant velocity": []}
    first = max(prior.m, 2)
    for k, targets in segmented_frames(rec, range(first, len(truth), step),
                                       make_segmenters(rec, cfg.segment), cfg.register,
                                       read_workers=1):
        hist = truth[k - prior.m:k]
        if not (np.isfinite(hist).all() and np.isfinite(truth[k]).all()):
            continue
        if sum(t is not None for t in targets) < 2:
            continue
        prior.reset()
        preds = {"database": prior.predict(hist)[0],
                 "constant velocity": constant_velocity(hist[-2], hist[-1])}

        def correspond(x, targets=targets):
            return register(model, x, rec.cameras, targets, cfg.register)

        def refine(x, corr, targets=targets):
            return register(model, x, rec.cameras, targets, cfg.register, reuse_wings=corr)

        for name, xp in preds.items():
            x = update(model, xp, P, correspond, cfg.filter, refine).x
            rows[name].append(np.r_[wing_errors(xp, truth[k]), wing_errors(x, truth[k]),
                                    body_turn_deg(x, truth[k])])
    return {n: np.array(r).reshape(-1, 7) for n, r in rows.items()}


def _cell(v: np.ndarray) -> str:
    return f"{np.median(v):.1f} / {np.percentile(v, 90):.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path, help="folder of flights (motion.csv, calibration.csv)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--step", type=int, default=2, help="every this many frames")
    ap.add_argument("--flights", nargs="+", default=None, help="names of sub-folders")
    args = ap.parse_args()
    flights = flight_folders(args.folder, args.flights)
    cfg = TrackConfig()
    print("| flight | prediction | frames | predicted stroke | predicted psi | psi > 30 | "
          "updated stroke | updated deviation | updated psi | psi > 30 | body after |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for flight in flights:
            rec_dir = Path(tmp) / flight.name
            synthesize(rec_dir, flight_config(flight, args.seed, masks=False), overwrite=True)
            for name, a in one_step(rec_dir, args.step, cfg).items():
                if not len(a):
                    continue
                print(f"| {flight.name} | {name} | {len(a)} | {_cell(a[:, 0])} | "
                      f"{_cell(a[:, 2])} | {100 * np.mean(a[:, 2] > 30):.0f} % | "
                      f"{_cell(a[:, 3])} | {_cell(a[:, 4])} | {_cell(a[:, 5])} | "
                      f"{100 * np.mean(a[:, 5] > 30):.0f} % | {np.median(a[:, 6]):.1f} |",
                      flush=True)
    print("cells: median / 90th percentile (deg) of the worse wing; psi: rotation about the "
          "span; body after: the body's turn from the truth after the update, median")


if __name__ == "__main__":
    main()
