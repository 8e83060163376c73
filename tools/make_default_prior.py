"""Make the motion-prior database that flytrack ships (src/flytrack/data/prior/).

The paper grew its database from manually digitized and then tracked take-offs (380
voluntary and 111 escape samples). flytrack has no tracked real take-offs to ship, so its
default database is the ground truth of synthetic take-offs: the wing kinematics of the
synthetic generator (flapping at 220-300 Hz with 140-160 deg amplitude). Being scaled in
time when matched, it serves other frame rates and wingbeat frequencies; for other insects
or unusual kinematics pass your own tracked pose.csv files with ``--prior``.

Run: python tools/make_default_prior.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flytrack.synth import POSE_COLUMNS, make_trajectory, write_table

OUT = Path(__file__).resolve().parents[1] / "src" / "flytrack" / "data" / "prior"
FPS = 6000.0
N = 480
#: seeds used for nothing else (benchmarks use 9000+, tests below 1000)
SEQUENCES = [("voluntary", 501), ("voluntary", 502), ("escape", 503)]


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    t = np.arange(N) / FPS
    for scenario, seed in SEQUENCES:
        traj = make_trajectory(scenario, N / FPS, np.random.default_rng(seed))
        poses = traj.poses(t)
        data = {"frame": np.arange(N), "time_s": t}
        for i, c in enumerate(POSE_COLUMNS[2:]):
            data[c] = poses[:, i]
        write_table(OUT / f"{scenario}_{seed}.csv", POSE_COLUMNS, data)
        print(f"wrote {scenario}_{seed}.csv ({N} frames at {FPS:g} frames/s)")


if __name__ == "__main__":
    main()
