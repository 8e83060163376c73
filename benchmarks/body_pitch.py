"""How well the body's silhouettes pin down its pitch when the body's shape is not known.

Run: python benchmarks/body_pitch.py FOLDER [--flights exp102] [--seeds 1 2] [--frames 16]

FOLDER holds real flights (``motion.csv`` and ``calibration.csv`` each), drawn as
``real_flights.py`` draws them: an unlike fly (a humped thorax, an abdomen that may droop)
through the flight's rig. At ``--frames`` frames, from the true poses, the model's body is
bent in two ways: a dorsal hump (its centreline's three middle control points raised, in
mm for a 2.5 mm fly) and its abdomen raised about the thorax (deg; negative droops it).
For each bend the pose offsets shared by all the frames (a pitch about the body's y axis
and a shift along its x and z) that make the body and head overlap the body masks best
(soft IoU, Powell) are found. Their pitch is the pitch error that shape would track with.

What it shows: a ridge. Many bends overlap the masks about as well as the best, at pitch
offsets several degrees apart, so fitting the body's shape to its silhouettes cannot
remove a pitch bias that comes from the fly's shape (README, "The deviation error").
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from flytrack.io import POSE_COLUMNS, load_recording, read_csv_columns
from flytrack.kinematics import pose_kinematics
from flytrack.model import FlyShape
from flytrack.register import frame_targets
from flytrack.shape_fit import _mask_boxes, model_iou
from flytrack.synth import synthesize
from real_flights import flight_config, flight_folders

HUMPS_MM = (0.0, 0.05, 0.10)
ABDOMEN_DEG = (-6, -3, 0, 3, 6, 9, 12)


def bent(shape: FlyShape, hump_mm: float, abdomen_deg: float) -> FlyShape:
    """The shape with a dorsal hump (dorsal is -z) and its abdomen raised (the centreline's
    two tail control points turned about the third)."""
    c = np.array(shape.centerline, float)
    c[1:4, 1] -= hump_mm * (shape.length / 2.5) * np.array([0.6, 1.0, 0.8])
    c[0:2, 1] -= (c[0:2, 0] - c[2, 0]) * np.tan(np.deg2rad(abdomen_deg))
    return replace(shape, centerline=tuple(map(tuple, c)))


def offset(poses: np.ndarray, p) -> np.ndarray:
    """Poses (N, 15) pitched by p[0] deg about their body y axis and shifted by p[1], p[2]
    mm along their body x and z."""
    out = poses.copy()
    rb = Rotation.from_quat(poses[:, 3:7])
    out[:, 3:7] = (rb * Rotation.from_rotvec([0.0, np.deg2rad(p[0]), 0.0])).as_quat()
    out[:, :3] = poses[:, :3] + rb.apply([p[1], 0.0, p[2]])
    return out


def body_pitch(poses: np.ndarray, rec) -> np.ndarray:
    return pose_kinematics(poses, rec.fps, up=rec.up)["body_pitch_deg"]


def run(flight: Path, seed: int, n_frames: int, tmp: Path) -> list[tuple]:
    rec_dir = tmp / f"{flight.name}_{seed}"
    synthesize(rec_dir, flight_config(flight, seed, masks=False), overwrite=True)
    rec = load_recording(rec_dir)
    cols = read_csv_columns(rec_dir / "truth.csv", POSE_COLUMNS, what="truth")
    truth = np.column_stack([cols[c] for c in POSE_COLUMNS[2:]])
    info = json.loads((rec_dir / "synth.json").read_text())
    shape = FlyShape(**info["shape"])
    frames = np.linspace(0.2, 0.8, n_frames) * (len(truth) - 1)
    frames = [int(k) for k in np.round(frames)]
    targets = [frame_targets(rec, k) for k in frames]
    keep = [i for i, t in enumerate(targets) if sum(v is not None for v in t) >= 2]
    poses = truth[[frames[i] for i in keep]]
    targets = [targets[i] for i in keep]
    boxes = [_mask_boxes(t, "body") for t in targets]
    rows = []
    for h in HUMPS_MM:
        for a in ABDOMEN_DEG:
            shp = bent(shape, h, a)

            def cost(p, shp=shp):
                moved = offset(poses, p * np.array([1.0, 0.01, 0.01]))
                return -float(np.mean([model_iou(shp, x, rec.cameras, t, mask_boxes=b)
                                       for x, t, b in zip(moved, targets, boxes,
                                                          strict=True)]))

            res = minimize(cost, np.zeros(3), method="Powell",
                           options={"maxfev": 60, "xtol": 1e-2, "ftol": 1e-5})
            moved = offset(poses, res.x * np.array([1.0, 0.01, 0.01]))
            pitch = float(np.median(body_pitch(moved, rec) - body_pitch(poses, rec)))
            rows.append((h, a, -float(res.fun), pitch))
    droop = info.get("fly", {}).get("abdomen_droop_deg", float("nan"))
    print(f"\n{flight.name} seed {seed}: {len(poses)} frames; the drawn fly's abdomen droops "
          f"{droop:.1f} deg")
    print(f"{'hump mm':>8s} {'abdomen deg':>11s} {'body IoU':>9s} {'pitch error':>11s}")
    for h, a, v, p in rows:
        print(f"{h:8.2f} {a:11.0f} {v:9.4f} {p:11.2f}")
    best = max(v for _, _, v, _ in rows)
    near = [p for _, _, v, p in rows if v >= best - 0.002]
    print(f"best IoU {best:.4f}; the {len(near)} bends within 0.002 of it have pitch errors "
          f"{min(near):.1f} to {max(near):.1f} deg")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path, help="folder of flights (motion.csv, calibration.csv)")
    ap.add_argument("--flights", nargs="+", default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--frames", type=int, default=16)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for flight in flight_folders(args.folder, args.flights):
            for seed in args.seeds:
                run(flight, seed, args.frames, Path(tmp))


if __name__ == "__main__":
    main()
