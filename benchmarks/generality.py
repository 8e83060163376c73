"""Tracking across rigs and animals the defaults were not made for.

Run: python benchmarks/generality.py [--frames 150] [--seeds 9701 9702]

Each variant changes one thing of the default synthetic take-off (voluntary, 3 cameras,
512 x 512, 6000 frames/s, a fly 90 px long): frame rate, image size and fly size in pixels,
number of cameras, size of the fly. Tracked from the noisy init points with the default
prior; r.m.s. of the raw poses' kinematics against truth, and the frames whose status is
ok. A recording "loses the fly" when a wing is more than 30 deg off.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from flytrack.evaluate import compare_kinematics, flag_line, flag_scores
from flytrack.io import load_recording
from flytrack.kinematics import pose_kinematics
from flytrack.prior import default_database, read_pose_csv
from flytrack.synth import SynthConfig, synthesize
from flytrack.track import track_recording
from flytrack.track_output import write_track

VARIANTS = {
    "default": {},
    "3000 fps": {"fps": 3000.0},
    "12000 fps": {"fps": 12000.0},
    "256 px, fly 50 px": {"size": 256, "fly_px": 50.0},
    "1024 px, fly 180 px": {"size": 1024, "fly_px": 180.0},
    "2 cameras": {"cameras": 2},
    "4 cameras": {"cameras": 4},
    "fly 0.85x": {"shape_scale": 0.85},
    "fly 1.15x": {"shape_scale": 1.15},
    "escape": {"scenario": "escape"},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--seeds", type=int, nargs="+", default=[9701, 9702])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    args = ap.parse_args()
    prior = default_database()
    print(f"generality: {args.frames} frames, seeds {args.seeds}")
    print(f"{'variant':22s} {'seed':>5s} {'pos%BL':>7s} {'roll':>6s} {'stroke':>7s} "
          f"{'dev':>6s} {'aoa':>6s} {'worst':>6s} {'ok':>8s} {'fps':>5s}")
    flags = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.variants:
            for seed in args.seeds:
                kw = VARIANTS[name]
                frames = args.frames * (2 if kw.get("fps") == 12000.0 else 1)
                rec_dir = Path(tmp) / f"{name.replace(' ', '_')}_{seed}"
                synthesize(rec_dir, SynthConfig(frames=frames, seed=seed, masks=False, **kw))
                rec = load_recording(rec_dir)
                t0 = time.perf_counter()
                res = track_recording(rec, prior=prior)
                dt = time.perf_counter() - t0
                write_track(res, rec_dir / "track", up=rec.up)
                f = flag_scores(rec_dir / "track", rec_dir / "truth_kinematics.csv")
                flags.append(f)
                truth = read_pose_csv(rec_dir / "truth.csv")[:res.n]
                length = 2.5 * kw.get("shape_scale", 1.0)
                e = compare_kinematics(pose_kinematics(res.state, rec.fps),
                                       pose_kinematics(truth, rec.fps), length)
                ok = sum(s == "ok" for s in res.status)
                print(f"{name:22s} {seed:5d} {e['position_pct_bl']:7.2f} {e['roll']:6.2f} "
                      f"{e['stroke']:7.2f} {e['deviation']:6.2f} {e['aoa']:6.2f} "
                      f"{e['worst_wing_deg']:6.1f} {f'{ok}/{res.n}':>8s} {res.n / dt:5.1f}"
                      f"  wrong {f['wrong']} flagged {f['wrong_flagged']}/{f['right_flagged']}"
                      + ("  LOST" if e["worst_wing_deg"] > 30 else ""), flush=True)
                if not np.isfinite(e["stroke"]):
                    print("  (no wing scored)")


    print(flag_line(flags))
    print("flagged column: wrong frames flagged / right frames flagged")


if __name__ == "__main__":
    main()
