"""End-to-end tracking speed: frames read, segmentation, prediction, registration + SPKF.

Run: python benchmarks/speed.py [--frames 300] [--repeats 2] [--one-way] [--no-span-search]
                                [--database-only]

Tracks a synthetic voluntary take-off (3 cameras, 512 x 512, PNG frames on disk, read
and segmented ahead in threads) and prints frames/s and the time per frame of each stage:
those of the tracker's thread add up to the wall time; segmentation runs alongside.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from flytrack.io import load_recording
from flytrack.prior import default_database
from flytrack.span_search import SpanSearchConfig
from flytrack.synth import SynthConfig, synthesize
from flytrack.track import TrackConfig, track_recording


def machine_reference() -> float:
    """Milliseconds for a fixed workload of small numpy operations (what the tracker's
    glue is made of): this machine's speed at the time, to compare runs by."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(30, 3)), rng.normal(size=(3, 3))
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(20000):
            np.linalg.norm(a @ b, axis=1).sum()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=9501)
    ap.add_argument("--one-way", action="store_true", help="track forward only (as --one-way)")
    ap.add_argument("--no-span-search", action="store_true",
                    help="no search about the wings' span once done (as --no-span-search)")
    ap.add_argument("--database-only", action="store_true",
                    help="predict from the database alone (as --database-only)")
    args = ap.parse_args()
    config = TrackConfig(both_ways=not args.one_way,
                         span_search=SpanSearchConfig(enabled=not args.no_span_search),
                         own_wingbeats=not args.database_only)
    with tempfile.TemporaryDirectory() as tmp:
        rec_dir = Path(tmp) / "rec"
        synthesize(rec_dir, SynthConfig(frames=args.frames, seed=args.seed, masks=False))
        prior = default_database()
        best = None
        for _ in range(args.repeats):
            rec = load_recording(rec_dir)
            t0 = time.perf_counter()
            r = track_recording(rec, prior=prior, config=config)
            dt = time.perf_counter() - t0
            if best is None or dt < best[0]:
                best = (dt, r)
    dt, r = best
    ref = machine_reference()
    print(f"track{' (forward only)' if args.one_way else ''}: {r.n} frames, 3 cameras, "
          f"512 x 512 PNG: {dt:.1f} s, {r.n / dt:.1f} frames/s "
          f"(best of {args.repeats}); mean iterations {r.iterations.mean():.2f}")
    print(f"{'stage (tracker thread)':26s} {'ms/frame':>9s}")
    main = {k: v for k, v in r.timing.items() if k != "segment"}
    for k, v in main.items():
        print(f"{k:26s} {1e3 * v / r.n:9.2f}")
    print(f"{'other':26s} {1e3 * (dt - sum(main.values())) / r.n:9.2f}")
    print(f"{'segment (own thread)':26s} {1e3 * r.timing['segment'] / r.n:9.2f}")
    print(f"machine reference (small numpy operations): {ref:.0f} ms; the same code runs "
          "proportionally slower when this is higher")


if __name__ == "__main__":
    main()
