"""Tracking real fly motion through real rigs, drawn as flies unlike the tracker's model.

Run: python benchmarks/real_flights.py FLIGHTS [--seeds 1 2] [--init clicks auto]
                                              [--flights exp099 ...] [--views 0,1]
                                              [--prior default|others]
                                              [--one-way] [--no-span-search]
                                              [--noise 0.03] [--shutter-us 150]
                                              [--no-legs] [--no-defocus]
                                              [--every 2]

FLIGHTS is a folder of real flights, one sub-folder each with ``motion.csv`` (the columns
of pose.csv, in flytrack's conventions) and ``calibration.csv`` (DLT, 11 rows, one column
per camera, top-left pixels, 512 x 512 images, gravity along +z). The flights themselves
are not part of flytrack: point this at where you keep them.

Each flight is synthesized with ``synth --motion`` through its own calibration (an unlike
fly, its image noise and clicks drawn per seed; default noise, blur and defocus), tracked
from the noisy init points and from automatic initialization with the defaults, and scored
against the motion: r.m.s. raw and after removing each quantity's median bias (position
in % of body length; angle of attack mid-stroke only), the worst wing error (stroke or
deviation) of any frame, the frames that are wrong (a wing's stroke or deviation more than
30 deg off or the body roll more than 20 deg off) among the frames where the fly is in at
least two views (and, column ``whole``, those of them where every part of the fly, body and
either wing, is whole in at least two views: not cut by an image's border, where a wing can
be out of sight), how many of the wrong ones are flagged (status not ``ok``), frames/s and
the statuses, and the model/foreground overlap (IoU, mean over views and frames).
``--views 0,1`` keeps only those cameras (two-camera rigs). ``--prior others`` predicts
with a database of real motion instead of the shipped one (the generator's): each flight
is tracked with the other flights of FLIGHTS as its database (leave one out), as a lab
passes its own digitized flights with ``flytrack track --prior``. ``--one-way`` and
``--no-span-search`` track as ``flytrack track`` does with those options (faster, and
how much less accurate). ``--noise``, ``--shutter-us``, ``--no-legs`` and ``--no-defocus``
draw the same flights with another image model (the image noise, the exposure that blurs
the moving wings, the legs, the defocus): how much the result depends on the images.
``--every 2`` keeps every second frame of each flight: the same motion filmed by a camera
half as fast (3000 frames/s for flights at 6000), twice the motion between frames.

The original MATLAB tracker, on the real videos of these flights, agreed with manual
digitizing to about 5 deg (body axis, wing span) and 8 deg (wing leading edge), median.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np

from flytrack.errors import FlytrackError, InputError
from flytrack.evaluate import flag_line, flag_scores, frame_errors, read_kinematics
from flytrack.io import load_recording
from flytrack.prior import MotionDatabase, default_database, read_pose_csv
from flytrack.span_search import SpanSearchConfig
from flytrack.synth import SynthConfig, synthesize
from flytrack.track import TrackConfig, track_recording
from flytrack.track_output import write_track

#: body length and wing length (mm) of the known flights (their README); others: defaults
LENGTHS = {"exp099": (2.46, 2.25), "exp102": (2.42, 2.33), "exp035": (2.77, 2.29)}
QUANTITIES = ("position", "roll", "pitch", "yaw", "stroke", "deviation", "aoa")
#: truth_masks.h5 bits of the body and head, the left wing and the right wing
TRUTH_BITS = (1, 2, 4)
LIMITS = {"position": 3, "roll": 5, "pitch": 3, "yaw": 3, "stroke": 3, "deviation": 3, "aoa": 10}


def flight_folders(folder: Path, names=None) -> list[Path]:
    """The sub-folders of ``folder`` that hold a flight (``motion.csv``), only those named
    ``names`` when given; exits with a message when there is none."""
    flights = sorted(p for p in folder.iterdir() if (p / "motion.csv").exists())
    if names:
        flights = [p for p in flights if p.name in names]
    if not flights:
        raise SystemExit(f"{folder}: no sub-folder with motion.csv"
                         + (f" named {' or '.join(names)}" if names else ""))
    return flights


def flight_config(flight: Path, seed: int, calibration: Path | None = None,
                  motion: Path | None = None, **options) -> SynthConfig:
    """The synthetic recording of a real flight: its motion (or ``motion``) through its
    calibration (or ``calibration``), 512 x 512, drawn as an unlike fly of its body and wing
    lengths; ``options``: other SynthConfig fields (the image model)."""
    body, wing = LENGTHS.get(flight.name, (None, None))
    return SynthConfig(motion=str(motion or flight / "motion.csv"),
                       calibration=str(calibration or flight / "calibration.csv"),
                       image_size=(512, 512), up=(0.0, 0.0, -1.0), body_length=body,
                       wing_length=wing, seed=seed, **options)


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def _unbiased(x: np.ndarray) -> np.ndarray:
    fin = np.isfinite(x)
    return x - np.median(x[fin]) if fin.any() else x


def score(track_dir: Path, rec_dir: Path, body_length: float) -> dict:
    """Errors of a track's kinematics.csv against the recording's truth."""
    est = read_kinematics(track_dir / "kinematics.csv")
    truth = read_kinematics(rec_dir / "truth_kinematics.csv")
    err = frame_errors(est, truth, body_length)
    frames = err["frame"]
    ie = {int(f): i for i, f in enumerate(est["frame"])}
    it = {int(f): i for i, f in enumerate(truth["frame"])}
    dp = np.column_stack([np.asarray(est[a])[[ie[f] for f in frames]]
                          - np.asarray(truth[a])[[it[f] for f in frames]] for a in "xyz"])
    out = {"raw": {}, "unbiased": {}}
    out["raw"]["position"] = _rms(100 * np.linalg.norm(dp, axis=1) / body_length)
    dpu = dp - np.nanmedian(dp, axis=0)
    out["unbiased"]["position"] = _rms(100 * np.linalg.norm(dpu, axis=1) / body_length)
    for a in ("roll", "pitch", "yaw"):
        out["raw"][a] = _rms(err[f"{a}_deg"])
        out["unbiased"][a] = _rms(_unbiased(err[f"{a}_deg"]))
    for q in ("stroke", "deviation", "aoa"):
        sides = [err[f"{s}_{q}_deg"] for s in ("left", "right")]
        out["raw"][q] = _rms(np.concatenate(sides))
        out["unbiased"][q] = _rms(np.concatenate([_unbiased(e) for e in sides]))
    wing = np.max(np.abs(np.stack([err[f"{s}_{q}_deg"] for s in ("left", "right")
                                   for q in ("stroke", "deviation")])), axis=0)
    wrong = (wing > 30) | (np.abs(err["roll_deg"]) > 20) | ~np.isfinite(wing)
    out["worst_wing"] = float(np.nanmax(wing)) if np.isfinite(wing).any() else float("nan")
    # frames where the fly is in at least two views, and where each part (body and head,
    # either wing) is whole (not cut by the image's border) in at least two (truth masks)
    with h5py.File(rec_dir / "truth_masks.h5") as f:
        names = [k for k in f if k != "pipette"]
        seen = np.zeros(len(f[names[0]]), int)
        whole = np.zeros((3, len(seen)), int)
        for n in names:
            m = f[n][:]
            flat = m.reshape(len(m), -1)
            # the bits of the pixels within 3 px of the image's border, per frame
            edge = np.bitwise_or.reduce(np.concatenate(
                [m[:, :3].reshape(len(m), -1), m[:, -3:].reshape(len(m), -1),
                 m[:, :, :3].reshape(len(m), -1), m[:, :, -3:].reshape(len(m), -1)], axis=1),
                axis=1)
            for i, bit in enumerate(TRUTH_BITS):
                shown = np.count_nonzero(flat & bit, axis=1) > 20
                whole[i] += shown & (edge & bit == 0)
                if i == 0:  # the body in this view: the fly is
                    seen += shown
    in_view = seen[frames - frames[0]] >= 2
    in_whole = np.all(whole[:, frames - frames[0]] >= 2, axis=0)
    status = np.genfromtxt(track_dir / "pose.csv", delimiter=",", names=True, dtype=None,
                           encoding="utf-8")["status"]
    flagged = np.asarray(status) != "ok"
    out["wrong"] = int((wrong & in_view).sum())
    out["wrong_flagged"] = int((wrong & in_view & flagged).sum())
    out["right_flagged"] = int((~wrong & in_view & flagged).sum())
    out["in_view"] = int(in_view.sum())
    out["wrong_whole"] = int((wrong & in_whole).sum())
    # the bias-removed r.m.s. again over those frames only: how the tracker does where it
    # sees the whole fly (the other frames are flagged, quality.py)
    out["whole"] = {"frames": int(in_whole.sum()),
                    "roll": _rms(_unbiased(err["roll_deg"][in_whole]))}
    for q in ("stroke", "deviation", "aoa"):
        out["whole"][q] = _rms(np.concatenate([_unbiased(err[f"{s}_{q}_deg"][in_whole])
                                               for s in ("left", "right")]))
    return out


def slower_motion(flight: Path, every: int, tmp: Path) -> Path:
    """The flight's motion as a camera ``every`` times slower films it: every ``every``-th
    row of ``motion.csv``, numbered again from 0 with its times kept (so that its rate is
    the table's over ``every``), written in ``tmp``."""
    lines = (flight / "motion.csv").read_text().splitlines()
    rows = [line.split(",", 1) for line in lines[1::every] if line.strip()]
    out = tmp / f"{flight.name}_every{every}.csv"
    out.write_text("\n".join([lines[0], *(f"{i},{rest[1]}" for i, rest in enumerate(rows))])
                   + "\n")
    return out


def run(flight: Path, seed: int, init: str, prior, tmp: Path, views,
        config: TrackConfig | None = None, image: dict | None = None, every: int = 1) -> dict:
    rec_dir = tmp / f"{flight.name}_{seed}_{init}"
    cal = flight / "calibration.csv"
    if views is not None:
        cols = np.loadtxt(cal, delimiter=",", ndmin=2)[:, views]
        cal = tmp / f"{flight.name}_views.csv"
        np.savetxt(cal, cols, delimiter=",", fmt="%.12g")
    image = dict(image or {})
    motion = None
    if every > 1:  # played at its own rate, the table's over ``every``
        motion = slower_motion(flight, every, tmp)
        image["fps"] = None
    synthesize(rec_dir, flight_config(flight, seed, cal, motion, **image), overwrite=True)
    rec = load_recording(rec_dir)
    t0 = time.perf_counter()
    try:
        result = track_recording(rec, prior=prior,
                                 config=replace(config or TrackConfig(), auto_init=init == "auto"))
    except FlytrackError as exc:
        return {"failed": str(exc).split(": ", 1)[-1][:70]}
    dt = time.perf_counter() - t0
    write_track(result, rec_dir / "track", up=rec.up)
    res = score(rec_dir / "track", rec_dir, LENGTHS.get(flight.name, (2.5,))[0])
    res["flags"] = flag_scores(rec_dir / "track", rec_dir / "truth_kinematics.csv")
    res["fps"] = result.n / dt
    iou = np.asarray(result.iou, float)
    res["iou"] = float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")
    res["status"] = dict(Counter(result.status))
    res.update(flight=flight.name, seed=seed, init=init)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path, help="folder of flights (motion.csv, calibration.csv)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--init", nargs="+", default=["clicks", "auto"], choices=["clicks", "auto"])
    ap.add_argument("--flights", nargs="+", default=None, help="names of sub-folders")
    ap.add_argument("--views", default=None, help="keep these cameras, e.g. 0,1")
    ap.add_argument("--prior", choices=["default", "others"], default="default",
                    help="the shipped database, or the other flights of FOLDER")
    ap.add_argument("--one-way", action="store_true", help="track forward only")
    ap.add_argument("--no-span-search", action="store_true",
                    help="no search about the wings' span once done")
    ap.add_argument("--noise", type=float, default=None, help="image noise (fraction of white)")
    ap.add_argument("--shutter-us", type=float, default=None, help="exposure (microseconds)")
    ap.add_argument("--no-legs", action="store_true", help="draw the fly without legs")
    ap.add_argument("--no-defocus", action="store_true", help="draw the images in focus")
    ap.add_argument("--every", type=int, default=1,
                    help="every N-th frame only: a camera N times slower (default 1)")
    args = ap.parse_args()
    if args.every < 1:
        raise SystemExit(f"real_flights.py: --every: expected a whole number of at least 1, "
                         f"got {args.every}")
    config = TrackConfig(both_ways=not args.one_way,
                         span_search=SpanSearchConfig(enabled=not args.no_span_search))
    image = {}  # the image model's options changed from the default
    if args.noise is not None:
        image["noise"] = args.noise
    if args.shutter_us is not None:
        image["shutter_s"] = 1e-6 * args.shutter_us
    if args.no_legs:
        image["legs"] = False
    if args.no_defocus:
        image["defocus"] = False
    try:  # the image model's options checked once, before any flight is drawn
        SynthConfig(**image)
    except InputError as exc:
        raise SystemExit(f"real_flights.py: {exc}") from None
    flights = flight_folders(args.folder, args.flights)
    views = None if args.views is None else [int(v) for v in args.views.split(",")]
    all_flights = flight_folders(args.folder)
    if args.prior == "others" and len(all_flights) < 2:
        raise SystemExit(f"{args.folder}: --prior others needs at least two flights")

    def prior_for(flight: Path) -> MotionDatabase:
        if args.prior == "default":
            return default_database()
        return MotionDatabase([read_pose_csv(p / "motion.csv") for p in all_flights
                               if p != flight])

    print(f"real flights: {[p.name for p in flights]}, seeds {args.seeds}, an unlike fly, "
          f"{'all cameras' if views is None else f'cameras {views}'}, prior: "
          f"{'shipped database' if args.prior == 'default' else 'the other flights'}"
          + "".join(f", {k} {v}" for k, v in image.items())
          + (", forward only" if args.one_way else "")
          + (", no span search" if args.no_span_search else "")
          + (f", one frame in {args.every}" if args.every > 1 else ""))
    print("r.m.s. raw / bias-removed: position % BL, angles deg; AoA mid-stroke; "
          "wrong = wing > 30 or roll > 20 deg off (fly in >= 2 views), flagged = status not ok")
    head = (f"{'flight':8s} {'seed':>4s} {'init':6s} "
            + " ".join(f"{q[:8]:>11s}" for q in QUANTITIES)
            + f" {'worst':>6s} {'wrong':>8s} {'whole':>5s} {'flagged':>8s} {'IoU':>5s} "
            f"{'fps':>5s}  statuses")
    print(head)
    summary = []
    with tempfile.TemporaryDirectory() as tmp:
        for flight in flights:
            for init in args.init:
                for seed in args.seeds:
                    r = run(flight, seed, init, prior_for(flight), Path(tmp), views, config,
                            image, args.every)
                    if "failed" in r:
                        print(f"{flight.name:8s} {seed:4d} {init:6s} initialization failed: "
                              f"{r['failed']}", flush=True)
                        continue
                    summary.append(r)
                    cells = " ".join(f"{r['raw'][q]:5.1f}/{r['unbiased'][q]:5.1f}"
                                     for q in QUANTITIES)
                    st = ", ".join(f"{k} {v}" for k, v in sorted(r["status"].items()))
                    print(f"{flight.name:8s} {seed:4d} {init:6s} {cells} {r['worst_wing']:6.1f} "
                          f"{r['wrong']:3d}/{r['in_view']:<4d} {r['wrong_whole']:5d} "
                          f"{r['wrong_flagged']:3d}/"
                          f"{r['right_flagged']:<4d} {r['iou']:5.2f} {r['fps']:5.1f}  {st}",
                          flush=True)
    if summary:
        met = [all(r["unbiased"][q] <= LIMITS[q] for q in QUANTITIES) and r["wrong"] == 0
               for r in summary]
        print(f"limits (bias-removed) {LIMITS}, no wrong frame: met in {sum(met)} of "
              f"{len(summary)} runs")
        print(f"wrong frames: {sum(r['wrong'] for r in summary)}, of which "
              f"{sum(r['wrong_whole'] for r in summary)} where every part of the fly is whole "
              "(not cut by an image's border) in at least two views (column whole)")
        print("flagged column: wrong frames flagged / right frames flagged (in >= 2 views)")
        print(flag_line([r["flags"] for r in summary]) + " (every frame)")
        print("bias-removed r.m.s. over the frames where every part of the fly is whole in at "
              "least two views:")
        print(f"{'flight':8s} {'seed':>4s} {'init':6s} {'frames':>6s} {'roll':>5s} "
              f"{'stroke':>6s} {'deviat':>6s} {'aoa':>5s}")
        for r in summary:
            w = r["whole"]
            print(f"{r['flight']:8s} {r['seed']:4d} {r['init']:6s} {w['frames']:6d} "
                  f"{w['roll']:5.1f} {w['stroke']:6.1f} {w['deviation']:6.1f} {w['aoa']:5.1f}")


if __name__ == "__main__":
    main()
