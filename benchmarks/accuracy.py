"""Tracking accuracy on synthetic recordings with known truth (the paper's Fig. 11 check).

Run: python benchmarks/accuracy.py [--frames 300] [--seeds 9401 9402 ...] [--no-prior]
                                   [--auto-init]

Each recording: 3 cameras, 512 x 512, 6000 frames/s, default noise, motion blur and
defocus; tracked from its noisy init_points.csv (with ``--auto-init``: from the first
frame's masks alone, the points unused); r.m.s. errors against truth.csv by
flytrack.evaluate (the code path of ``flytrack demo``). Angle of attack is scored from the
first downstroke, mid-stroke. The seeds below were used by no test and for no tuning.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from flytrack.evaluate import QUANTITIES, evaluate_against_truth, flag_line, flag_scores
from flytrack.io import load_recording
from flytrack.prior import default_database
from flytrack.synth import SynthConfig, synthesize
from flytrack.track import TrackConfig, track_recording
from flytrack.track_output import write_track

LIMITS = {"voluntary": {"position_pct_bl": 2, "roll": 3, "pitch": 2, "yaw": 2, "stroke": 2,
                        "deviation": 3, "aoa": 10},
          "escape": {"stroke": 4}}


def run(scenario: str, seed: int, frames: int, prior, tmp: Path, auto_init: bool = False
        ) -> dict:
    rec_dir = tmp / f"{scenario}_{seed}"
    synthesize(rec_dir, SynthConfig(scenario=scenario, frames=frames, seed=seed))
    rec = load_recording(rec_dir)
    t0 = time.perf_counter()
    result = track_recording(rec, prior=prior, config=TrackConfig(auto_init=auto_init))
    dt = time.perf_counter() - t0
    write_track(result, rec_dir / "track", up=rec.up)
    res = evaluate_against_truth(rec_dir / "track", rec_dir / "truth.csv")
    res["fps"] = result.n / dt
    res["ok_frames"] = sum(s == "ok" for s in result.status)
    res["flags"] = flag_scores(rec_dir / "track", rec_dir / "truth_kinematics.csv")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seeds", type=int, nargs="+", default=[9401, 9402, 9403])
    ap.add_argument("--scenarios", nargs="+", default=["voluntary", "escape"])
    ap.add_argument("--no-prior", action="store_true", help="constant velocity only")
    ap.add_argument("--auto-init", action="store_true",
                    help="initialize from the masks alone, not from the init points")
    args = ap.parse_args()
    prior = None if args.no_prior else default_database()
    print(f"tracking accuracy: {args.frames} frames, 3 cameras, 512 x 512, seeds {args.seeds}, "
          f"prior {'none' if prior is None else 'default database'}, initialized "
          f"{'automatically' if args.auto_init else 'from the init points'}")
    cols = QUANTITIES + ("worst_wing_deg",)
    print(f"{'scenario':10s} {'seed':>5s} " + " ".join(f"{c[:9]:>9s}" for c in cols)
          + f" {'ok':>4s} {'fps':>5s}")
    flags = []
    with tempfile.TemporaryDirectory() as tmp:
        for scenario in args.scenarios:
            rows = []
            for seed in args.seeds:
                r = run(scenario, seed, args.frames, prior, Path(tmp), args.auto_init)
                rows.append(r)
                flags.append(r["flags"])
                f = r["flags"]
                print(f"{scenario:10s} {seed:5d} " + " ".join(f"{r[c]:9.2f}" for c in cols)
                      + f" {r['ok_frames']:4d} {r['fps']:5.1f}  wrong {f['wrong']}, flagged "
                      f"{f['wrong_flagged']} of them and {f['right_flagged']} right", flush=True)
            mean = {c: float(np.mean([r[c] for r in rows])) for c in cols}
            lim = LIMITS.get(scenario, {})
            verdict = all(mean[c] <= v for c, v in lim.items())
            print(f"{scenario:10s} {'mean':>5s} " + " ".join(f"{mean[c]:9.2f}" for c in cols)
                  + f"   limits {lim}: {'met' if verdict else 'NOT met'}")
            if scenario == "escape":
                lost = sum(r["worst_wing_deg"] > 30 for r in rows)
                print(f"escape: recordings with a wing more than 30 deg off: {lost}")
    print(flag_line(flags))


if __name__ == "__main__":
    main()
