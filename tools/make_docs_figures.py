"""Make the example figures in docs/ from tracked synthetic take-offs.

Run: python tools/make_docs_figures.py [--frames 240]

Synthesizes four voluntary take-offs (seeds 7001-7004), tracks each from its init points
with the default prior, and writes docs/flight_figure.png (the paper's Fig. 13 layout, seed
7001), docs/comparison_figure.png (its Fig. 17, all four) and docs/errors_figure.png (Fig.
11C, seed 7001 against its truth).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from flytrack.analysis import read_strokes, read_track
from flytrack.evaluate import read_kinematics, write_evaluation
from flytrack.io import load_recording
from flytrack.plot import compare_figure, flight_figure, write_figure
from flytrack.prior import default_database
from flytrack.synth import SynthConfig, synthesize
from flytrack.track import track_recording
from flytrack.track_output import write_track

DOCS = Path(__file__).resolve().parent.parent / "docs"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=240)
    args = ap.parse_args()
    prior = default_database()
    flights = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in (7001, 7002, 7003, 7004):
            rec_dir = Path(tmp) / f"rec{seed}"
            synthesize(rec_dir, SynthConfig(frames=args.frames, seed=seed, masks=False))
            rec = load_recording(rec_dir)
            out = Path(tmp) / f"trk{seed}"
            write_track(track_recording(rec, prior=prior), out, up=rec.up)
            flights.append((f"seed {seed}", read_kinematics(out / "kinematics.csv"),
                            read_strokes(out / "strokes.csv")))
            if seed == 7001:
                poses = read_track(out)
                fig = flight_figure(flights[0][1], flights[0][2], poses.state, poses.shape,
                                    title="synthetic voluntary take-off, seed 7001")
                write_figure(fig, DOCS / "flight_figure", formats=("png",), dpi=110)
                write_evaluation(out, rec_dir / "truth.csv")
                shutil.copy(out / "errors.png", DOCS / "errors_figure.png")
            print(f"tracked seed {seed}", flush=True)
        fig, _ = compare_figure(flights)
        write_figure(fig, DOCS / "comparison_figure", formats=("png",), dpi=110)
    print(f"wrote {DOCS}/flight_figure.png, comparison_figure.png, errors_figure.png")


if __name__ == "__main__":
    main()
