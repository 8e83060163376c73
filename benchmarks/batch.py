"""Batch speed-up on a local Dask cluster: 4 recordings on 1 worker, then on 2.

Run: python benchmarks/batch.py [--frames 150] [--size 512]

Each recording is a synthetic voluntary take-off (3 cameras); the same four are tracked
with 1 and with 2 single-threaded worker processes (the issue asks for >= 1.7 x on 2).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from flytrack.batch import run_batch
from flytrack.synth import SynthConfig, synthesize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", type=int, default=512)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        recs = [synthesize(Path(tmp) / f"rec{s}", SynthConfig(frames=args.frames, size=args.size,
                                                              seed=s, masks=False))
                for s in (8801, 8802, 8803, 8804)]
        times = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            rows = run_batch(recs, Path(tmp) / f"out{workers}", workers=workers)
            times[workers] = time.perf_counter() - t0
            assert all(r["status"] != "failed" for r in rows), rows
        speed = times[1] / times[2]
        print(f"4 recordings x {args.frames} frames, 3 cameras, {args.size} px")
        print(f"{'workers':>7s} {'seconds':>8s} {'frames/s':>9s}")
        for w, t in times.items():
            print(f"{w:7d} {t:8.1f} {4 * args.frames / t:9.1f}")
        print(f"speed-up on 2 workers: {speed:.2f} x (limit 1.7): "
              f"{'met' if speed >= 1.7 else 'NOT met'}")


if __name__ == "__main__":
    main()
