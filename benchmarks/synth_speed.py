"""How long ``flytrack synth`` takes for a default recording (300 frames, 3 x 512 x 512).

Run: python benchmarks/synth_speed.py [--frames N] [--size PX] [--cameras C]
Prints a table: wall time, frames/s and camera-frames/s, with and without blur and masks.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from flytrack.synth import SynthConfig, synthesize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--cameras", type=int, default=3)
    args = ap.parse_args()
    rows = []
    variants = [("default (blur, defocus, masks)", {}),
                ("no motion blur", {"motion_blur": False}),
                ("no truth masks", {"masks": False})]
    for label, kw in variants:
        cfg = SynthConfig(frames=args.frames, size=args.size, cameras=args.cameras, seed=123, **kw)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            synthesize(Path(tmp) / "rec", cfg)
            dt = time.perf_counter() - t0
        rows.append((label, dt, args.frames / dt, args.frames * args.cameras / dt))
    print(f"flytrack synth: {args.frames} frames, {args.cameras} cameras, "
          f"{args.size} x {args.size}")
    print(f"{'variant':34s} {'wall s':>8s} {'frames/s':>9s} {'cam-frames/s':>13s}")
    for label, dt, fps, cfps in rows:
        print(f"{label:34s} {dt:8.2f} {fps:9.1f} {cfps:13.1f}")


if __name__ == "__main__":
    main()
