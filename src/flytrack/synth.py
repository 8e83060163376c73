"""Synthetic recordings with known ground truth (the paper's Fig. 11 check).

A recording is made from the same generative model the tracker uses, seen by a rig of
near-orthogonal calibrated cameras, along a take-off trajectory given as a function of
continuous time (so that motion blur integrates over the shutter). Images are formed as
back-lit shadows: ``I = B * prod(1 - (1 - tau_part) * coverage_part) + noise`` with a
vignetted bright background B that contains a static pipette, a dark opaque body, two
translucent wings (darker where they overlap) and thin legs that are not in the model.
The fly is defocused by its distance from each camera's focal plane.

Scenarios (randomised per seed within the ranges of the paper and its sources):

- ``voluntary``: wings held dorsally, then flapping at 220-270 Hz with stroke amplitude
  140-160 deg, U-shaped deviation and an angle of attack near 40 deg at mid-stroke that
  flips at the reversals; one stroke later the fly jumps, climbs and pitches up.
- ``escape``: the fly jumps first, flaps from 300 Hz slowing towards 240-270 Hz with
  left-right asymmetric strokes, and rolls at several thousand deg/s before recovering.

This generator is a test bench, not the world: nothing in the tracker may depend on its
particular choices.
"""

from __future__ import annotations

import json
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from . import __version__
from .camera import Camera, dlt_from_projection, write_dlt_csv
from .errors import InputError
from .io import POSE_COLUMNS, atomic_path, prepare_output_dir, write_table
from .kinematics import KINEMATICS_COLUMNS, body_quaternion, pose_kinematics, wing_quaternion
from .model import LANDMARKS, FlyModel, FlyShape, make_state
from .render import bounding_box, render_rings

__all__ = [
    "POSE_COLUMNS",
    "SCENARIOS",
    "SynthConfig",
    "Trajectory",
    "make_rig",
    "make_trajectory",
    "synthesize",
    "write_table",
]

SCENARIOS = ("voluntary", "escape")
LABEL_BITS = {"body": 1, "left_wing": 2, "right_wing": 4, "legs": 8}
_SS = 4  # supersampling of the fly's silhouettes: geometrically exact edges
D2R = math.pi / 180.0


@dataclass(frozen=True)
class SynthConfig:
    """What to synthesize. Lengths in mm, times in s, intensities in [0, 1]."""

    scenario: str = "voluntary"
    frames: int = 300
    seed: int = 0
    fps: float = 6000.0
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

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise InputError(f"Expected scenario one of {SCENARIOS}, got {self.scenario!r}")
        if not 2 <= self.cameras <= 4:
            raise InputError(f"Expected 2 to 4 cameras, got {self.cameras}")
        if self.frames < 1:
            raise InputError(f"Expected at least 1 frame, got {self.frames}")
        if not self.fps > 0:
            raise InputError(f"Expected a positive frame rate, got {self.fps}")
        if not 32 <= self.size <= 4096:
            raise InputError(f"Expected an image size from 32 to 4096 px, got {self.size}")
        if not 0 <= self.noise < 0.5:
            raise InputError(f"Expected noise from 0 to 0.5 (fraction of white), got {self.noise}")
        if self.orientation not in ("upright", "random"):
            raise InputError(f"Expected orientation 'upright' or 'random', got "
                             f"{self.orientation!r}")
        if not 0 <= self.proportions < 0.5:
            raise InputError(f"Expected proportions from 0 to 0.5, got {self.proportions}")
        if not self.fly_px > 0 or not self.shape_scale > 0:
            raise InputError(
                f"Expected positive fly_px and shape_scale, got {self.fly_px}, {self.shape_scale}"
            )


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


# -- trajectories ------------------------------------------------------------------------------
def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass
class Trajectory:
    """A take-off as a function of time: ``poses(t)`` for any times (s), and its parameters."""

    scenario: str
    params: dict = field(default_factory=dict)

    # wing parameters, per wing side: left then right
    def _phase(self, t):
        p = self.params
        s = np.clip(t - p["t_flap"], 0.0, None)
        f0, f1, tau = p["freq_start"], p["freq_end"], p["freq_tau"]
        # f(s) = f1 + (f0 - f1) exp(-s / tau) (+ slow drift); phase = 2 pi int f
        cyc = f1 * s + (f0 - f1) * tau * (1.0 - np.exp(-s / tau))
        cyc = cyc + p["freq_drift"] * f1 * s * s / (2 * p["duration"])
        return 2.0 * np.pi * cyc

    def wing_angles(self, t, side: str):
        """(theta, phi, psi) in radians for wing ``side`` at times t."""
        p = self.params[side]
        ph = self._phase(t) + p["phase_lag"]
        theta = p["stroke_mean"] - 0.5 * p["amplitude"] * np.cos(ph)
        dev = p["dev_mean"] + p["dev_amp"] * np.cos(2.0 * ph + p["dev_phase"])
        k = p["rot_sharpness"]
        flip = np.tanh(k * np.sin(ph + p["rot_advance"])) / np.tanh(k)
        # the flip is zero before flapping starts: wings held with the chord across the plane
        psi = 0.5 * np.pi - (0.5 * np.pi - p["aoa_mid"]) * flip
        return theta, dev, psi

    def body(self, t):
        """Position (..., 3) and yaw, pitch, roll (radians) at times t."""
        p = self.params
        t = np.asarray(t, dtype=float)
        s = np.clip(t - p["t_jump"], 0.0, None)
        tau = p["jump_tau"]
        disp = s - tau * (1.0 - np.exp(-s / tau))
        pos = np.asarray(p["start"]) + disp[..., None] * np.asarray(p["velocity"])
        # wingbeat-synchronous bobbing of the body after take-off
        bob = p["bob_amp"] * np.sin(self._phase(t)) * _smoothstep(s / 0.004)
        pos = pos + bob[..., None] * np.array([0.0, 0.0, 1.0])
        g = _smoothstep(s / p["pitch_time"])
        pitch = p["pitch_start"] + (p["pitch_end"] - p["pitch_start"]) * g
        yaw = p["yaw_start"] + p["yaw_rate"] * s
        if self.scenario == "escape":
            rise, fall = p["roll_rise"], p["roll_fall"]
            up_ = _smoothstep(s / rise)
            down_ = _smoothstep((s - rise) / fall)
            roll = p["roll_start"] + p["roll_peak"] * (up_ - down_)
        else:
            roll = p["roll_start"] + p["roll_amp"] * np.sin(2 * np.pi * s / p["roll_period"])
        return pos, yaw, pitch, roll

    def poses(self, t) -> np.ndarray:
        """States (..., 15) at times t (s)."""
        t = np.asarray(t, dtype=float)
        pos, yaw, pitch, roll = self.body(t)
        qb = body_quaternion(yaw, pitch, roll)
        qlw = wing_quaternion(*self.wing_angles(t, "left_wing"), "left_wing")
        qrw = wing_quaternion(*self.wing_angles(t, "right_wing"), "right_wing")
        return make_state(pos, qb, qlw, qrw)


def make_trajectory(scenario: str, duration: float, rng: np.random.Generator) -> Trajectory:
    """A random take-off of the given scenario lasting ``duration`` seconds."""
    if scenario not in SCENARIOS:
        raise InputError(f"Expected scenario one of {SCENARIOS}, got {scenario!r}")
    u = rng.uniform
    heading = u(-np.pi, np.pi)
    p: dict = {"duration": float(max(duration, 1e-3)), "heading": heading}
    start = np.array([u(-0.5, 0.5), u(-0.5, 0.5), u(-3.2, -2.4)])
    if scenario == "voluntary":
        freq = u(220.0, 270.0)
        p.update(t_flap=u(0.0005, 0.0025), freq_start=freq * u(1.0, 1.04), freq_end=freq,
                 freq_tau=0.01, freq_drift=u(-0.03, 0.03))
        p["t_jump"] = p["t_flap"] + u(0.6, 1.0) / freq
        speed, elev = u(60.0, 110.0), u(50.0, 75.0) * D2R
        p.update(jump_tau=u(0.004, 0.008), pitch_start=u(-5.0, 15.0) * D2R,
                 pitch_end=u(35.0, 50.0) * D2R, pitch_time=u(0.015, 0.03),
                 yaw_start=heading, yaw_rate=u(-4.0, 4.0), roll_start=u(-5.0, 5.0) * D2R,
                 roll_amp=u(3.0, 12.0) * D2R, roll_period=u(0.03, 0.08), bob_amp=u(0.005, 0.02))
        amp = u(140.0, 160.0) * D2R
        sym = {"amplitude": amp, "stroke_mean": u(-5.0, 5.0) * D2R, "dev_mean": u(0.0, 6.0) * D2R,
               "dev_amp": u(8.0, 14.0) * D2R, "dev_phase": u(-0.3, 0.3),
               "aoa_mid": u(35.0, 45.0) * D2R, "rot_sharpness": u(2.5, 4.0),
               "rot_advance": u(0.0, 0.25)}
        for side in ("left_wing", "right_wing"):
            w = dict(sym)
            w["amplitude"] = amp + u(-2.0, 2.0) * D2R
            w["phase_lag"] = u(-0.03, 0.03)
            p[side] = w
    else:
        p.update(t_jump=u(0.0, 0.001), freq_start=u(295.0, 305.0), freq_end=u(240.0, 270.0),
                 freq_tau=u(0.008, 0.015), freq_drift=0.0)
        p["t_flap"] = p["t_jump"] + u(0.0005, 0.0015)
        speed, elev = u(100.0, 150.0), u(40.0, 70.0) * D2R
        sign = rng.choice([-1.0, 1.0])
        p.update(jump_tau=u(0.002, 0.004), pitch_start=u(-5.0, 15.0) * D2R,
                 pitch_end=u(20.0, 55.0) * D2R, pitch_time=u(0.01, 0.025),
                 yaw_start=heading, yaw_rate=u(-10.0, 10.0), roll_start=u(-5.0, 5.0) * D2R,
                 roll_peak=sign * u(50.0, 90.0) * D2R, roll_rise=u(0.012, 0.02),
                 roll_fall=u(0.015, 0.025), bob_amp=u(0.01, 0.03))
        for i, side in enumerate(("left_wing", "right_wing")):
            asym = (1 if i == 0 else -1) * sign
            p[side] = {
                "amplitude": u(140.0, 160.0) * D2R + asym * u(5.0, 12.0) * D2R,
                "stroke_mean": u(-5.0, 5.0) * D2R,
                "dev_mean": u(0.0, 6.0) * D2R + asym * u(2.0, 6.0) * D2R,
                "dev_amp": u(8.0, 16.0) * D2R, "dev_phase": u(-0.5, 0.5),
                "aoa_mid": u(35.0, 50.0) * D2R, "rot_sharpness": u(2.0, 4.0),
                "rot_advance": u(0.0, 0.3), "phase_lag": u(-0.06, 0.06),
            }
    for side in ("left_wing", "right_wing"):  # keep the stroke inside +-88 deg
        w = p[side]
        w["amplitude"] = min(w["amplitude"], 2 * (88 * D2R - abs(w["stroke_mean"])))
    az = heading + u(-0.5, 0.5)
    p["velocity"] = (speed * np.array([math.cos(elev) * math.cos(az),
                                       math.cos(elev) * math.sin(az), math.sin(elev)])).tolist()
    p["start"] = start.tolist()
    return Trajectory(scenario, p)


def random_proportions(shape: FlyShape, rng: np.random.Generator, amount: float) -> FlyShape:
    """The shape with its length, width profile, head and wings each changed at random by up
    to +-``amount`` (a fraction), the width profile smoothly along the body."""
    from .shape_fit import reshape, scale_wings

    inner = len(shape.body_radius) - 2
    a = np.log1p(amount)
    width = rng.uniform(-a, a) + 0.3 * rng.uniform(-a, a, inner)
    out = reshape(shape, np.r_[rng.uniform(-a, a), width, rng.uniform(-a, a)])
    return scale_wings(out, float(np.exp(rng.uniform(-a, a))))


def random_start_orientation(traj: Trajectory, rng: np.random.Generator) -> None:
    """Start the take-off from a body orientation uniform over SO(3) (upside down too)."""
    p = traj.params
    yaw, pitch, roll = Rotation.random(random_state=rng).as_euler("ZYX")
    d_pitch = p["pitch_end"] - p["pitch_start"]
    p.update(yaw_start=float(yaw), pitch_start=float(pitch), roll_start=float(roll),
             pitch_end=float(pitch + d_pitch))


def stroke_frequency(traj: Trajectory, t) -> np.ndarray:
    """The generator's instantaneous wingbeat frequency (Hz) at times t."""
    dt = 1e-6
    return (traj._phase(np.asarray(t) + dt) - traj._phase(np.asarray(t) - dt)) / (
        2 * dt * 2 * np.pi)


# -- images ------------------------------------------------------------------------------------
@dataclass
class _CameraLook:
    camera: Camera
    background: np.ndarray  # float32 (H, W), noiseless, pipette included
    focus_depth: float
    defocus_per_mm: float
    noise_scale: np.ndarray  # float32 (H, W): noise standard deviation at the background
    pipette: np.ndarray  # bool (H, W): where the pipette is in the image


def _pipette_geometry(tip: np.ndarray):
    """Rings of a vertical glass pipette (a tapered tube below its tip), world mm."""
    z = np.linspace(0.0, -20.0, 6)
    r = 0.22 + 0.03 * -z
    phi = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    return tip + np.stack([r[:, None] * np.cos(phi), r[:, None] * np.sin(phi),
                           np.broadcast_to(z[:, None], (6, 16))], axis=-1)


def _background(camera: Camera, rng: np.random.Generator,
                pipette_rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A camera's noiseless background (float32) and its pipette mask (bool)."""
    h, w = camera.height, camera.width
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = w * rng.uniform(0.4, 0.6), h * rng.uniform(0.4, 0.6)
    r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.5 * max(h, w)) ** 2
    level = rng.uniform(0.78, 0.92)
    vign = rng.uniform(0.12, 0.25)
    grad = rng.uniform(-0.04, 0.04) * (xx / w - 0.5) + rng.uniform(-0.04, 0.04) * (yy / h - 0.5)
    bg = level * (1.0 - vign * r2 + grad)
    # the pipette: a translucent glass shadow with darker walls
    cov = np.zeros((h, w), np.uint8)
    render_rings(pipette_rings, camera, cov)
    wall = cv2.morphologyEx(cov, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    wall = cv2.GaussianBlur(wall, (0, 0), 0.7)
    shadow = (1.0 - 0.2 * cov.astype(np.float32) / 255) * (
        1.0 - 0.45 * wall.astype(np.float32) / 255)
    return np.clip(bg * shadow, 0.0, 1.0).astype(np.float32), (cov > 0) | (wall > 0)


_LEG_HIPS = np.array([[0.40, 0.10, 0.28], [0.22, 0.12, 0.32], [0.02, 0.12, 0.30]])
_LEG_KNEES = np.array([[0.65, 0.45, 0.55], [0.22, 0.55, 0.60], [-0.35, 0.50, 0.55]])
_LEG_FEET = np.array([[0.85, 0.55, 0.95], [0.20, 0.70, 1.05], [-0.60, 0.60, 0.95]])


def _leg_polylines(shape: FlyShape) -> np.ndarray:
    """Body-frame leg polylines (6, 3, 3): hip, knee, foot of each leg, scaled to the fly."""
    s = shape.length / 2.5
    legs = []
    for sign in (-1.0, 1.0):
        m = np.array([1.0, sign, 1.0])
        for i in range(3):
            legs.append(np.stack([_LEG_HIPS[i] * m, _LEG_KNEES[i] * m, _LEG_FEET[i] * m]) * s)
    return np.array(legs)


class _Renderer:
    """Renders frames of one trajectory in one rig (vectorised over parts and sub-samples)."""

    def __init__(self, cfg: SynthConfig, model: FlyModel, traj: Trajectory,
                 looks: list[_CameraLook], rng: np.random.Generator):
        self.cfg, self.model, self.traj, self.looks, self.rng = cfg, model, traj, looks, rng
        self.legs = _leg_polylines(model.shape)
        ss = np.linspace(-0.5, 0.5, 5) if cfg.motion_blur else np.zeros(1)
        self.sub = ss * cfg.shutter_s
        self.tau_body = rng.uniform(0.10, 0.20)
        self.tau_wing = rng.uniform(0.60, 0.72)
        self.tau_leg = rng.uniform(0.35, 0.5)
        self.leg_px = max(1, int(round(0.05 * cfg.fly_px / 2.5)))
        self.edge_light = rng.uniform(0.1, 0.25)
        self.edge_px = max(0.5, 0.035 * cfg.fly_px)

    def frame(self, k: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Images (uint8) and label masks of frame k in every camera."""
        t = k / self.cfg.fps
        poses = self.traj.poses(t + self.sub)  # (S, 15)
        mid = poses[len(poses) // 2]
        model = self.model
        rings = {}
        for p in ("body", "head"):
            rings[p] = [model.world_rings(mid, p)]
        for p in ("left_wing", "right_wing"):
            g = model.parts[p].rings
            w = model.transform(poses, p, g.reshape(-1, 3))  # (S, n, 3)
            rings[p] = list(w.reshape((len(poses),) + g.shape))
        legs_world = model.transform(mid, "body", self.legs.reshape(-1, 3))
        allpts = np.concatenate([np.reshape(r, (-1, 3)) for v in rings.values() for r in v]
                                + [legs_world])
        images, labels = [], []
        for look in self.looks:
            img, lab = self._render(look, rings, mid, allpts, legs_world)
            images.append(img)
            labels.append(lab)
        return images, labels

    def _render(self, look: _CameraLook, rings, mid, allpts, legs_world):
        cam, cfg = look.camera, self.cfg
        depth = float(cam.depth(mid[:3]))
        sigma = abs(depth - look.focus_depth) * look.defocus_per_mm if cfg.defocus else 0.0
        pad = int(3 * sigma) + 4
        box = bounding_box(cam.project(allpts), cam, pad=pad)
        x0, y0, x1, y1 = box
        h, w = y1 - y0, x1 - x0
        label = np.zeros((cam.height, cam.width), np.uint8)
        noise = np.empty((cam.height, cam.width), np.float32)
        cv2.randn(noise, 0.0, 1.0)  # 3x faster than numpy's normals; seeded in synthesize()
        noise *= look.noise_scale
        img = look.background + noise
        if h > 0 and w > 0 and np.all(cam.depth(allpts) > 0):
            lab = label[y0:y1, x0:x1]
            body = np.zeros((h, w), np.uint8)
            for part in ("body", "head"):
                render_rings(rings[part][0], cam, body, box=box, supersample=_SS)
            # the cuticle is thinner towards the silhouette's edge: lighter there
            inside = cv2.distanceTransform((body >= 128).view(np.uint8), cv2.DIST_L2, 3)
            tau_b = self.tau_body + self.edge_light * np.exp(-inside / self.edge_px)
            t_roi = 1.0 - (1.0 - tau_b) * (body.astype(np.float32) / 255.0)
            roi = np.zeros((h, w), np.uint8)
            n_sub = len(rings["left_wing"])
            for side in ("left_wing", "right_wing"):
                acc = np.zeros((h, w), np.float32)
                for j, r in enumerate(rings[side]):
                    roi[:] = 0
                    render_rings(r, cam, roi, box=box, closed_outline=True, supersample=_SS)
                    acc += roi
                    if j == n_sub // 2:
                        lab |= (roi >= 128).astype(np.uint8) * np.uint8(LABEL_BITS[side])
                t_roi *= 1.0 - ((1.0 - self.tau_wing) / (255.0 * n_sub)) * acc
            legs = np.zeros((h, w), np.uint8)
            px = np.round((cam.project(legs_world) - [x0, y0]) * 16).astype(np.int32)
            cv2.polylines(legs, list(px.reshape(-1, 3, 2)), False, 255, self.leg_px,
                          cv2.LINE_AA, 4)
            t_roi *= 1.0 - (1.0 - self.tau_leg) * (legs.astype(np.float32) / 255.0)
            solid = body >= 128
            lab |= solid.astype(np.uint8) * np.uint8(LABEL_BITS["body"])
            lab |= ((legs >= 128) & ~solid).astype(np.uint8) * np.uint8(LABEL_BITS["legs"])
            if sigma > 0.3:
                t_roi = cv2.GaussianBlur(t_roi, (0, 0), sigma)
            bg = look.background[y0:y1, x0:x1]
            # shot noise: darker pixels are less noisy (scale by the square root of intensity)
            img[y0:y1, x0:x1] = bg * t_roi + noise[y0:y1, x0:x1] * np.sqrt(t_roi)
        return cv2.convertScaleAbs(img, alpha=255.0), label


# -- writing -----------------------------------------------------------------------------------
def _write_recording_toml(path: Path, cfg: SynthConfig, names: list[str]) -> None:
    lines = [
        "# synthetic recording made by flytrack synth (see synth.json for the generator's",
        "# parameters); truth.csv, truth_kinematics.csv and truth_masks.h5 hold the truth",
        f"fps = {float(cfg.fps)!r}",
        'calibration = "calibration.csv"',
        'init_points = "init_points.csv"',
        "up = [0.0, 0.0, 1.0]",
        'pixel_origin = "top-left"',
        "",
    ]
    for n in names:
        lines += ["[[cameras]]", f'name = "{n}"', f'frames = "{n}/*.png"',
                  f'background = "{n}_background.png"', ""]
    path.write_text("\n".join(lines))


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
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
    shape = FlyShape().scaled(cfg.shape_scale)
    if cfg.proportions > 0:
        shape = random_proportions(shape, rng, cfg.proportions)
    model = FlyModel(shape)
    duration = cfg.frames / cfg.fps
    traj = make_trajectory(cfg.scenario, duration, rng)
    if cfg.orientation == "random":
        random_start_orientation(traj, rng)
    cams = make_rig(rng, cfg.cameras, cfg.size, fly_px=cfg.fly_px * cfg.shape_scale,
                    fly_length=shape.length, target=np.array(traj.params["start"]) + [0, 0, 2.0])
    start = np.array(traj.params["start"])
    tip = start + np.array([0.0, 0.0, -(0.42 * shape.length)])
    pipette = _pipette_geometry(tip)
    looks = [
        _CameraLook(c, bg, float(c.depth(start)), 0.25 * cfg.fly_px / 90.0,
                    (cfg.noise * np.sqrt(bg / 0.85)).astype(np.float32), pip)
        for c in cams
        for bg, pip in [_background(c, rng, pipette)]
    ]
    renderer = _Renderer(cfg, model, traj, looks, rng)
    times = np.arange(cfg.frames) / cfg.fps
    poses = traj.poses(times)

    with atomic_path(out, directory=True) as tmp:
        names = [c.name for c in cams]
        for n in names:
            (tmp / n).mkdir()
        for look in looks:  # a background as if averaged over 16 frames
            bg = look.background + (cfg.noise / 4) * rng.standard_normal(
                look.background.shape, dtype=np.float32)
            cv2.imwrite(str(tmp / f"{look.camera.name}_background.png"),
                        np.clip(bg * 255 + 0.5, 0, 255).astype(np.uint8))
        write_dlt_csv(tmp / "calibration.csv", np.stack([dlt_from_projection(c.P) for c in cams]))
        _write_recording_toml(tmp / "recording.toml", cfg, names)
        # init points: the six landmarks at the first frame, with ~1 px of click noise
        lm = model.landmarks(poses[0])
        rows = ["point,camera,u,v"]
        for name in LANDMARKS:
            for c in cams:
                uv = c.project(lm[name]) + rng.normal(0.0, 0.7, 2)
                rows.append(f"{name},{c.name},{uv[0]:.3f},{uv[1]:.3f}")
        (tmp / "init_points.csv").write_text("\n".join(rows) + "\n")
        table = np.column_stack([np.arange(cfg.frames), times, poses])
        write_table(tmp / "truth.csv", POSE_COLUMNS,
                    {c: (table[:, i].astype(int) if i == 0 else table[:, i])
                     for i, c in enumerate(POSE_COLUMNS)})
        kin = pose_kinematics(poses, cfg.fps)
        write_table(tmp / "truth_kinematics.csv", KINEMATICS_COLUMNS, kin)
        meta = {
            "generator": f"flytrack {__version__}",
            "config": asdict(cfg),
            "trajectory": {"scenario": traj.scenario, **traj.params},
            "shape": asdict(shape),
            "wingbeat_frequency_hz": float(np.mean(stroke_frequency(
                traj, times[times > traj.params["t_flap"]])) if np.any(
                times > traj.params["t_flap"]) else float("nan")),
            "appearance": {"tau_body": renderer.tau_body, "tau_wing": renderer.tau_wing,
                           "tau_leg": renderer.tau_leg},
            "label_bits": LABEL_BITS,
        }
        (tmp / "synth.json").write_text(json.dumps(_jsonable(meta), indent=2) + "\n")
        _write_frames(tmp, cfg, renderer, names, progress)
    return out


def _write_frames(tmp: Path, cfg: SynthConfig, renderer: _Renderer, names: list[str],
                  progress) -> None:
    masks_file = None
    if cfg.masks:
        import h5py

        masks_file = h5py.File(tmp / "truth_masks.h5", "w")
        dsets = [
            masks_file.create_dataset(n, (cfg.frames, cfg.size, cfg.size), np.uint8,
                                      chunks=(1, cfg.size, cfg.size), compression="lzf")
            for n in names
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
            for k in range(cfg.frames):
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
