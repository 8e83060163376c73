"""Initialization: from noisy clicks and fully automatic (no clicks), on random flies.

Run: python benchmarks/init.py [--n 20] [--first-seed 11201]

Each recording: one synthetic frame, 3 cameras, 512 x 512, the body's orientation uniform
over all rotations (upside down too), the fly 0.85-1.15 times the default size with random
proportions (+-15 %), default noise, blur and defocus. The seeds are printed; the default
ones were used in no development (9801-9980 and 10001-10100 were) and no earlier
measurement (10301-10620 and 10701-11120 were).

- clicks: the six points projected from the truth into every view, each moved 1-2 px in a
  random direction, then the tracker's initialization of the first frame;
- automatic: flytrack.autoinit from the masks alone; its time includes segmenting the
  first frame.

Body orientation error is the angle between the estimated and true body rotations; wing
error the angle between the estimated and true wing rotations (all three angles);
length error of the fitted body length against the true one. A failure that initialization
reports (a clear error) is counted as reported, not as a silent wrong start.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from flytrack.autoinit import auto_initialize
from flytrack.errors import RecordingError
from flytrack.io import load_recording
from flytrack.model import LANDMARKS, FlyModel, FlyShape
from flytrack.prior import read_pose_csv
from flytrack.register import frame_targets
from flytrack.shape_fit import body_iou
from flytrack.synth import SynthConfig, synthesize
from flytrack.track import TrackConfig, initial_state


def _clicks(rec, shape: FlyShape, truth: np.ndarray, rng) -> dict:
    """The six init points of the true pose in every view, each 1-2 px off at random."""
    lm = FlyModel(shape).landmarks(truth)
    out = {}
    for name in LANDMARKS:
        uv = np.array([c.project(lm[name]) for c in rec.cameras])
        r, a = rng.uniform(1.0, 2.0, len(uv)), rng.uniform(0.0, 2 * np.pi, len(uv))
        out[name] = uv + np.column_stack([r * np.cos(a), r * np.sin(a)])
    return out


def _angle(a, b) -> float:
    return float(np.rad2deg((Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=11201)
    args = ap.parse_args()
    seeds = list(range(args.first_seed, args.first_seed + args.n))
    print(f"initialization on {args.n} random flies, seeds {seeds[0]}-{seeds[-1]}")
    print(f"{'seed':>5s} | {'clicks: body':>12s} {'len %':>6s} {'IoU before/after':>17s} | "
          f"{'auto: body':>10s} {'wings':>11s} {'s':>5s}  result")
    good_click = good_auto = reported = silent = 0
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            rng = np.random.default_rng(seed)
            d = Path(tmp) / str(seed)
            synthesize(d, SynthConfig(frames=1, seed=seed, orientation="random",
                                      proportions=0.15, shape_scale=float(rng.uniform(0.85,
                                                                                      1.15)),
                                      masks=False))
            rec = load_recording(d)
            t0 = time.perf_counter()
            targets = frame_targets(rec, 0)
            t_segment = time.perf_counter() - t0
            truth = read_pose_csv(d / "truth.csv")[0]
            true_shape = FlyShape(**json.loads((d / "synth.json").read_text())["shape"])
            rec = replace(rec, init_points=_clicks(rec, true_shape, truth, rng))
            # from clicks
            x, shape = initial_state(rec, targets, None, TrackConfig(fit_shape=False))
            iou0 = body_iou(shape, x, rec.cameras, targets)
            x, shape = initial_state(rec, targets, None, TrackConfig(fit_shape=True))
            iou1 = body_iou(shape, x, rec.cameras, targets)
            eb = _angle(x[3:7], truth[3:7])
            el = 100 * (shape.length / true_shape.length - 1)
            ok_c = eb <= 3 and abs(el) <= 3
            good_click += ok_c
            # automatic
            t0 = time.perf_counter() - t_segment
            try:
                r = auto_initialize(rec.cameras, targets)
                dt = time.perf_counter() - t0
                times.append(dt)
                ab = _angle(r.state[3:7], truth[3:7])
                aw = [_angle(r.state[s], truth[s]) for s in (slice(7, 11), slice(11, 15))]
                ok_a = ab <= 5 and max(aw) <= 15
                good_auto += ok_a
                silent += not ok_a
                auto = (f"{ab:10.1f} {aw[0]:5.1f} {aw[1]:5.1f} {dt:5.2f}  "
                        + ("ok" if ok_a else "WRONG (not reported)"))
            except RecordingError as exc:
                dt = time.perf_counter() - t0
                times.append(dt)
                reported += 1
                why = str(exc).removeprefix("automatic initialization failed: ")
                auto = f"{'':10s} {'':11s} {dt:5.2f}  reported: {why[:110]}"
            print(f"{seed:5d} | {eb:12.2f} {el:6.2f} {iou0:8.3f} {iou1:8.3f} | {auto}",
                  flush=True)
    print(f"from clicks: body within 3 deg and length within 3 %: {good_click} of {args.n} "
          f"(need 19)")
    print(f"automatic: body within 5 deg and wings within 15 deg: {good_auto} of {args.n} "
          f"(need 18); failures reported {reported}, wrong starts not reported {silent}; "
          f"time {np.mean(times):.2f} s mean, {np.max(times):.2f} s max (limit 2 s)")


if __name__ == "__main__":
    main()
