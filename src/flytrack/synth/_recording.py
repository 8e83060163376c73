"""Synthetic recordings with known ground truth (the paper's Fig. 11 check, and past it).

Two ways to make one:

- a random take-off (:mod:`._trajectory`'s scenarios) seen by a random rig of
  near-orthogonal calibrated cameras;
- a given motion (a table with pose.csv's columns, e.g. a tracked real flight) through a
  given calibration (any that flytrack reads), as many cameras as it holds.

Either way the fly drawn is, by default, a fly that is not the tracker's model
(:mod:`._fly`); ``fly="model"`` draws the model itself for tests that need an exact match.
The recording is written in the DESIGN.md format with its truth: ``truth.csv`` (poses),
``truth_kinematics.csv``, ``truth_masks.h5`` and ``synth.json`` (the generator's
parameters).

This generator is a test bench, not the world: nothing in the tracker may depend on its
particular choices.
"""

from __future__ import annotations

import json
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import __version__
from ..camera import Camera, dlt_from_projection, write_dlt_csv
from ..errors import InputError
from ..io import POSE_COLUMNS, atomic_path, prepare_output_dir, write_table
from ..kinematics import KINEMATICS_COLUMNS, pose_kinematics
from ..model import LANDMARKS, FlyModel, FlyShape
from ._fly import FLIES, ModelFly, draw_unlike_fly
from ._images import LABEL_BITS, CameraLook, Renderer, background, pipette_geometry
from ._motion import MotionTable, read_motion
from ._trajectory import (
    SCENARIOS,
    make_trajectory,
    random_proportions,
    random_start_orientation,
    stroke_frequency,
)

__all__ = ["SynthConfig", "make_rig", "synthesize"]

D2R = math.pi / 180.0


@dataclass(frozen=True)
class SynthConfig:
    """What to synthesize. Lengths in mm, times in s, intensities in [0, 1].

    With ``motion`` (a pose table) and ``calibration`` (any calibration flytrack reads),
    the motion is drawn through that rig: ``scenario``, ``cameras``, ``fly_px``,
    ``shape_scale``, ``proportions`` and ``orientation`` do not apply; ``image_size``
    (width, height) is needed for calibrations without sizes (DLT, MultiCamSelfCal);
    ``fps`` None plays the table at its own rate; ``frame_range`` (start, stop) takes some
    of its rows; the fly's nominal shape is the default scaled to ``body_length`` (head tip
    to tail tip) and ``wing_length`` (hinge to tip).
    """

    scenario: str = "voluntary"
    frames: int = 300
    seed: int = 0
    fps: float | None = 6000.0
    cameras: int = 3
    size: int = 512
    noise: float = 0.012
    motion_blur: bool = True
    defocus: bool = True
    shutter_s: float = 50e-6
    fly_px: float = 90.0
    shape_scale: float = 1.0
    proportions: float = 0.0  # random changes of the fly's proportions, +- this fraction
    orientation: str = "upright"  # or "random": the body's start orientation uniform in SO(3)
    masks: bool = True
    fly: str = "unlike"  # or "model": the tracker's own model
    legs: bool = True
    pipette: bool = True
    init_points: bool = True
    motion: str | None = None
    calibration: str | None = None
    pixel_origin: str = "top-left"
    image_size: tuple | None = None
    up: tuple = (0.0, 0.0, 1.0)
    body_length: float | None = None
    wing_length: float | None = None
    frame_range: tuple | None = None

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise InputError(f"Expected scenario one of {SCENARIOS}, got {self.scenario!r}")
        if self.fly not in FLIES:
            raise InputError(f"Expected fly one of {FLIES}, got {self.fly!r}")
        if not 2 <= self.cameras <= 4:
            raise InputError(f"Expected 2 to 4 cameras, got {self.cameras}")
        if self.frames < 1:
            raise InputError(f"Expected at least 1 frame, got {self.frames}")
        if self.fps is None and self.motion is None:
            raise InputError("Expected a frame rate: only a motion table carries its own")
        if self.fps is not None and not self.fps > 0:
            raise InputError(f"Expected a positive frame rate, got {self.fps}")
        if not 32 <= self.size <= 4096:
            raise InputError(f"Expected an image size from 32 to 4096 px, got {self.size}")
        if not 0 <= self.noise < 0.5:
            raise InputError(f"Expected noise from 0 to 0.5 (fraction of white), got {self.noise}")
        if not 0 <= self.shutter_s < 1:
            raise InputError(f"Expected a shutter (exposure) from 0 to 1 s, got {self.shutter_s:g}")
        if self.orientation not in ("upright", "random"):
            raise InputError(f"Expected orientation 'upright' or 'random', got "
                             f"{self.orientation!r}")
        if not 0 <= self.proportions < 0.5:
            raise InputError(f"Expected proportions from 0 to 0.5, got {self.proportions}")
        if not self.fly_px > 0 or not self.shape_scale > 0:
            raise InputError(
                f"Expected positive fly_px and shape_scale, got {self.fly_px}, {self.shape_scale}"
            )
        if (self.motion is None) != (self.calibration is None):
            raise InputError("Expected a motion table and a calibration together (--motion "
                             "with --calibration)")
        for name in ("body_length", "wing_length"):
            v = getattr(self, name)
            if v is not None and not (0.1 <= v <= 100.0):
                raise InputError(f"Expected {name} from 0.1 to 100 mm, got {v}")
        up = np.asarray(self.up, float)
        if up.shape != (3,) or not np.linalg.norm(up) > 0:
            raise InputError(f"Expected up three numbers not all zero, got {self.up}")
        if self.image_size is not None:
            w, h = self.image_size
            if not (32 <= w <= 8192 and 32 <= h <= 8192):
                raise InputError(f"Expected an image size from 32 to 8192 px, got {w}x{h}")

    @property
    def from_motion(self) -> bool:
        return self.motion is not None


# -- the camera rig ----------------------------------------------------------------------------
_VIEWS = (
    (0.0, 1.0, 0.0),     # side view
    (-1.0, 0.0, 0.0),    # the other side view
    (0.0, 0.0, -1.0),    # from above
    (1.0, 1.0, -1.0),    # oblique
)


def _look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray, roll: float) -> np.ndarray:
    z = target - center
    z /= np.linalg.norm(z)
    down = -up - (-up @ z) * z
    if np.linalg.norm(down) < 1e-6:
        down = np.array([0.0, 1.0, 0.0]) - z[1] * z
    y = down / np.linalg.norm(down)
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    c, s = math.cos(roll), math.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def make_rig(rng: np.random.Generator, n_cameras: int, size: int, *, fly_px: float = 90.0,
             fly_length: float = 2.5, target=(0.0, 0.0, 0.0)) -> list[Camera]:
    """Near-orthogonal cameras looking at ``target`` with the fly ``fly_px`` pixels long."""
    target = np.asarray(target, dtype=float)
    up = np.array([0.0, 0.0, 1.0])
    cams = []
    for i in range(n_cameras):
        d = np.asarray(_VIEWS[i], dtype=float)
        d /= np.linalg.norm(d)
        # tilt the viewing direction by a few degrees in a random direction
        tilt = rng.uniform(3.0, 8.0) * D2R
        perp = np.cross(d, rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        d = math.cos(tilt) * d + math.sin(tilt) * perp
        dist = rng.uniform(180.0, 260.0)
        center = target - dist * d
        R = _look_at(center, target, up, rng.uniform(-8.0, 8.0) * D2R)
        f = fly_px * dist / fly_length * rng.uniform(0.97, 1.03)
        cx = (size - 1) / 2 + rng.uniform(-8, 8)
        cy = (size - 1) / 2 + rng.uniform(-8, 8)
        K = np.array([[f, 0.0, cx], [0.0, f * rng.uniform(0.995, 1.005), cy], [0.0, 0.0, 1.0]])
        cams.append(Camera(K, R, -R @ center, size, size, f"cam{i + 1}"))
    return cams


# -- the fly and its motion ---------------------------------------------------------------------
def nominal_shape(body_length: float | None, wing_length: float | None) -> FlyShape:
    """The default shape scaled to ``body_length`` (head tip to tail tip), its wings to
    ``wing_length`` (hinge to tip); what the clicks of a person give."""
    from ..shape_fit import scale_wings

    shape = FlyShape()
    if body_length is not None:
        shape = shape.scaled(body_length / shape.length)
    if wing_length is not None:
        shape = scale_wings(shape, wing_length / shape.wing_length)
    return shape


class _TableMotion:
    """A :class:`MotionTable` with the legs of a flying fly (folded, wobbling)."""

    def __init__(self, table: MotionTable, fps: float):
        self.table, self.fps = table, fps

    def poses(self, t):
        return self.table.poses(np.asarray(t, float) * self.table.fps / self.fps)

    @staticmethod
    def leg_state(t):
        return 1.0 + 0.08 * np.sin(2 * np.pi * np.asarray(t, float) / 0.02)


@dataclass
class _Plan:
    """Everything a recording is made of, before any pixel is drawn."""

    fps: float
    n: int
    shape: FlyShape       # nominal: the clicks' fly
    cams: list[Camera]
    motion: object        # poses(t), leg_state(t)
    poses: np.ndarray     # (n, 15) truth
    fly_px: float
    up: np.ndarray
    start: np.ndarray     # where the fly starts (pipette below it)
    meta: dict


def _plan_scenario(cfg: SynthConfig, rng: np.random.Generator) -> _Plan:
    shape = FlyShape().scaled(cfg.shape_scale)
    if cfg.proportions > 0:
        shape = random_proportions(shape, rng, cfg.proportions)
    duration = cfg.frames / cfg.fps
    traj = make_trajectory(cfg.scenario, duration, rng)
    if cfg.orientation == "random":
        random_start_orientation(traj, rng)
    cams = make_rig(rng, cfg.cameras, cfg.size, fly_px=cfg.fly_px * cfg.shape_scale,
                    fly_length=shape.length, target=np.array(traj.params["start"]) + [0, 0, 2.0])
    times = np.arange(cfg.frames) / cfg.fps
    flapping = times > traj.params["t_flap"]
    meta = {
        "trajectory": {"scenario": traj.scenario, **traj.params},
        "wingbeat_frequency_hz": float(np.mean(stroke_frequency(traj, times[flapping])))
        if np.any(flapping) else float("nan"),
    }
    return _Plan(float(cfg.fps), cfg.frames, shape, cams, traj, traj.poses(times), cfg.fly_px,
                 np.array([0.0, 0.0, 1.0]), np.array(traj.params["start"]), meta)


def _plan_motion(cfg: SynthConfig) -> _Plan:
    from ..calibration import detect_format, read_any_calibration

    table = read_motion(cfg.motion)
    if cfg.frame_range is not None:
        a, b = cfg.frame_range
        if not 0 <= a < b <= table.n:
            raise InputError(f"--frames: expected A:B within the motion's {table.n} rows, got "
                             f"{a}:{b}")
        table = table.sliced(a, b)
    fps = float(cfg.fps) if cfg.fps is not None else table.fps
    fmt = detect_format(cfg.calibration)
    sizes = None
    if fmt in ("dlt", "multicamselfcal"):
        if cfg.image_size is None:
            raise InputError(f"{cfg.calibration}: a {fmt} calibration has no image size; give "
                             "--size WxH")
        from ..camera import read_dlt_csv

        n_cams = len(read_dlt_csv(cfg.calibration)) if fmt == "dlt" else None
        sizes = [tuple(cfg.image_size)] * (n_cams or _count_mcsc(cfg.calibration))
    cams = read_any_calibration(cfg.calibration, sizes=sizes, pixel_origin=cfg.pixel_origin)
    if cfg.image_size is not None and fmt not in ("dlt", "multicamselfcal"):
        bad = [c for c in cams if (c.width, c.height) != tuple(cfg.image_size)]
        if bad:
            raise InputError(f"{cfg.calibration}: camera {bad[0].name!r} is for "
                             f"{bad[0].width}x{bad[0].height} images, --size asked for "
                             f"{cfg.image_size[0]}x{cfg.image_size[1]}")
    if not 1 <= len(cams) <= 8:
        raise InputError(f"{cfg.calibration}: expected 1 to 8 cameras, got {len(cams)}")
    shape = nominal_shape(cfg.body_length, cfg.wing_length)
    motion = _TableMotion(table, fps)
    poses = table.table
    # the fly's length in pixels: median over the cameras at the first frame
    lm = FlyModel(shape).landmarks(poses[0])
    lengths = [float(np.linalg.norm(c.project(lm["head"]) - c.project(lm["tail"])))
               for c in cams if c.depth(poses[0, :3]) > 0]
    fly_px = float(np.median(lengths)) if lengths else 90.0
    meta = {"motion": {"file": str(cfg.motion), "rows": table.n, "table_fps": table.fps,
                       "first_table_frame": int(table.frames[0])},
            "calibration": {"file": str(cfg.calibration), "format": fmt,
                            "pixel_origin": cfg.pixel_origin},
            "fly_length_px_first_frame": fly_px}
    up = np.asarray(cfg.up, float)
    return _Plan(fps, table.n, shape, cams, motion, poses, fly_px, up / np.linalg.norm(up),
                 poses[0, :3].copy(), meta)


def _count_mcsc(path) -> int:
    return len(list(Path(path).glob("camera*.Pmat.cal")))


# -- writing -----------------------------------------------------------------------------------
def _write_recording_toml(path: Path, plan: _Plan, names: list[str], calibration: str,
                          init_points: bool) -> None:
    up = ", ".join(repr(float(v)) for v in plan.up)
    lines = [
        "# synthetic recording made by flytrack synth (see synth.json for the generator's",
        "# parameters); truth.csv, truth_kinematics.csv and truth_masks.h5 hold the truth",
        f"fps = {float(plan.fps)!r}",
        f'calibration = "{calibration}"',
    ]
    if init_points:
        lines.append('init_points = "init_points.csv"')
    lines += [f"up = [{up}]", 'pixel_origin = "top-left"', ""]
    for n in names:
        lines += ["[[cameras]]", f'name = "{n}"', f'frames = "{n}/*.png"',
                  f'background = "{n}_background.png"', ""]
    path.write_text("\n".join(lines))


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def synthesize(out: str | Path, cfg: SynthConfig, *, overwrite: bool = False,
               progress=None) -> Path:
    """Write a synthetic recording into folder ``out`` (DESIGN.md format) and return it.

    ``progress`` is an optional callable given the number of frames done each time.
    """
    out = prepare_output_dir(out, overwrite=overwrite)
    rng = np.random.default_rng(cfg.seed)
    cv2.setRNGSeed(int(rng.integers(2**31)))  # image noise comes from OpenCV's generator
    plan = _plan_motion(cfg) if cfg.from_motion else _plan_scenario(cfg, rng)
    shape, cams = plan.shape, plan.cams
    # the unlike fly comes from its own stream, so that the model fly's images stay as they were
    fly_rng = np.random.default_rng([cfg.seed, 14])
    fly = ModelFly(shape) if cfg.fly == "model" else draw_unlike_fly(shape, fly_rng)
    tip = plan.start - plan.up * (0.42 * shape.length)
    pipette = pipette_geometry(tip, plan.up) if cfg.pipette else None
    looks = [
        CameraLook(c, bg, float(c.depth(plan.start)), 0.25 * plan.fly_px / 90.0,
                   (cfg.noise * np.sqrt(bg / 0.85)).astype(np.float32), pip)
        for c in cams
        for bg, pip in [background(c, rng, pipette)]
    ]
    renderer = Renderer(plan.fps, fly, plan.motion, looks, rng, fly_px=plan.fly_px,
                        motion_blur=cfg.motion_blur, defocus=cfg.defocus,
                        shutter_s=cfg.shutter_s, legs=cfg.legs, fly_rng=fly_rng)
    poses = plan.poses
    times = np.arange(plan.n) / plan.fps
    with atomic_path(out, directory=True) as tmp:
        names = [c.name for c in cams]
        for n in names:
            (tmp / n).mkdir()
        for look in looks:  # a background as if averaged over 16 frames
            bg = look.background + (cfg.noise / 4) * rng.standard_normal(
                look.background.shape, dtype=np.float32)
            cv2.imwrite(str(tmp / f"{look.camera.name}_background.png"),
                        np.clip(bg * 255 + 0.5, 0, 255).astype(np.uint8))
        if any(c.has_distortion for c in cams):
            from ..calibration import write_flytrack_toml

            calibration = "calibration.toml"
            write_flytrack_toml(tmp / calibration, cams)
        else:
            calibration = "calibration.csv"
            write_dlt_csv(tmp / calibration, np.stack([dlt_from_projection(c.P) for c in cams]))
        _write_recording_toml(tmp / "recording.toml", plan, names, calibration,
                              cfg.init_points)
        # init points: the six landmarks of the nominal fly at the first frame, with ~1 px of
        # click noise, in the views that see them
        lm = FlyModel(shape).landmarks(poses[0])
        rows = ["point,camera,u,v"]
        for name in LANDMARKS:
            for c in cams:
                uv = c.project(lm[name]) + rng.normal(0.0, 0.7, 2)
                if c.depth(lm[name]) > 0 and c.in_image(uv, margin=1.0):
                    rows.append(f"{name},{c.name},{uv[0]:.3f},{uv[1]:.3f}")
        if cfg.init_points:
            (tmp / "init_points.csv").write_text("\n".join(rows) + "\n")
        table = np.column_stack([np.arange(plan.n), times, poses])
        write_table(tmp / "truth.csv", POSE_COLUMNS,
                    {c: (table[:, i].astype(int) if i == 0 else table[:, i])
                     for i, c in enumerate(POSE_COLUMNS)})
        kin = pose_kinematics(poses, plan.fps, up=plan.up)
        write_table(tmp / "truth_kinematics.csv", KINEMATICS_COLUMNS, kin)
        meta = {
            "generator": f"flytrack {__version__}",
            "config": asdict(cfg),
            **plan.meta,
            "shape": asdict(shape),
            "fly": fly.describe(),
            "appearance": renderer.appearance(),
            "label_bits": LABEL_BITS,
        }
        (tmp / "synth.json").write_text(json.dumps(_jsonable(meta), indent=2) + "\n")
        _write_frames(tmp, plan.n, cams, renderer, cfg.masks, progress)
    return out


def _write_frames(tmp: Path, n_frames: int, cams: list[Camera], renderer: Renderer,
                  masks: bool, progress) -> None:
    names = [c.name for c in cams]
    masks_file = None
    if masks:
        import h5py

        masks_file = h5py.File(tmp / "truth_masks.h5", "w")
        dsets = [
            masks_file.create_dataset(c.name, (n_frames, c.height, c.width), np.uint8,
                                      chunks=(1, c.height, c.width), compression="lzf")
            for c in cams
        ]
        for n, look in zip(names, renderer.looks, strict=True):
            masks_file.create_dataset(f"pipette/{n}", data=look.pipette.astype(np.uint8),
                                      compression="lzf")
        masks_file.attrs["label_bits"] = json.dumps(LABEL_BITS)
        masks_file.attrs["description"] = (
            "per camera, frame, row, column: bit 1 body+head, 2 left wing, 4 right wing, 8 legs "
            "(geometric silhouettes at mid-shutter, before blur); pipette/<camera>: the static "
            "pipette's pixels"
        )
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    try:
        with ThreadPoolExecutor(max_workers=2) as pool:
            pending = []
            for k in range(n_frames):
                images, labels = renderer.frame(k)
                for n, img in zip(names, images, strict=True):
                    pending.append(pool.submit(cv2.imwrite, str(tmp / n / f"{k:06d}.png"), img,
                                               params))
                if masks_file is not None:
                    for d, lab in zip(dsets, labels, strict=True):
                        d[k] = lab
                if len(pending) > 64:
                    for f in pending:
                        if not f.result():
                            raise OSError(f"{tmp}: could not write a frame")
                    pending = []
                if progress is not None:
                    progress(1)
            for f in pending:
                if not f.result():
                    raise OSError(f"{tmp}: could not write a frame")
    finally:
        if masks_file is not None:
            masks_file.close()
