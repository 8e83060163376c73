"""Take-off trajectories as functions of continuous time (so that motion blur integrates
over the shutter), randomised per seed within the ranges of the paper and its sources.

- ``voluntary``: wings held dorsally, then flapping at 200-300 Hz with stroke amplitude
  140-160 deg; one stroke later the fly jumps, climbs, pitches up and banks.
- ``escape``: the fly jumps first, flaps from 300 Hz slowing towards 240-270 Hz with
  left-right asymmetric strokes, and rolls and pitches at several thousand deg/s.
- ``takeoff``: a voluntary take-off as real ones start: the wings folded over the abdomen
  at frame 0, raised over 10-20 ms each, one wing several ms before the other, then the
  first downstroke, the jump and flight.

The wingbeat is not a sinusoid: the stroke is between a sine and a triangle, with a
downstroke longer or shorter than the upstroke; the wing rotates fast at the reversals
(with an advance or a delay); the deviation traces a U, an oval or a figure-eight (its
first and second harmonics with random phases); both wings differ in amplitude, mean
stroke, deviation, angle of attack and phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..kinematics import body_quaternion, wing_quaternion
from ..model import FlyShape, make_state

__all__ = ["SCENARIOS", "Trajectory", "folded_wing_quaternion", "make_trajectory",
           "random_proportions", "random_start_orientation", "stroke_frequency"]

SCENARIOS = ("voluntary", "escape", "takeoff")
D2R = math.pi / 180.0
SIDES = ("left_wing", "right_wing")


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def folded_wing_quaternion(side: str, splay: float, elevation: float) -> np.ndarray:
    """Wing -> body quaternion (4,) of a wing folded over the abdomen: the span pointing
    back, ``splay`` (rad) out from the body axis and ``elevation`` (rad) dorsal, the blade
    flat over the back with its leading edge outwards."""
    sign = -1.0 if side == "left_wing" else 1.0
    u = np.array([-math.cos(splay), sign * math.sin(splay), -math.tan(elevation)])
    u /= np.linalg.norm(u)
    out = np.array([0.0, sign, 0.0])
    c = out - (out @ u) * u
    c /= np.linalg.norm(c)
    y = sign * u
    return Rotation.from_matrix(np.column_stack([c, y, np.cross(c, y)])).as_quat()


@dataclass
class Trajectory:
    """A take-off as a function of time: ``poses(t)`` for any times (s), and its parameters."""

    scenario: str
    params: dict = field(default_factory=dict)

    def _phase(self, t):
        p = self.params
        s = np.clip(np.asarray(t, dtype=float) - p["t_flap"], 0.0, None)
        f0, f1, tau = p["freq_start"], p["freq_end"], p["freq_tau"]
        # f(s) = f1 + (f0 - f1) exp(-s / tau) (+ slow drift); phase = 2 pi int f
        cyc = f1 * s + (f0 - f1) * tau * (1.0 - np.exp(-s / tau))
        cyc = cyc + p["freq_drift"] * f1 * s * s / (2 * p["duration"])
        return 2.0 * np.pi * cyc

    def wing_angles(self, t, side: str):
        """(theta, phi, psi) in radians for wing ``side`` at times t (flapping part)."""
        p = self.params[side]
        ph = self._phase(t) + p["phase_lag"]
        # unequal half-strokes: the phase runs faster in one of them
        phw = ph + p.get("skew", 0.0) * np.sin(ph)
        k = p.get("triangle", 0.0)  # 0: a sinusoid; towards 1: a triangle wave
        wave = np.arcsin(k * np.cos(phw)) / math.asin(k) if k > 1e-6 else np.cos(phw)
        theta = p["stroke_mean"] - 0.5 * p["amplitude"] * wave
        dev = (p["dev_mean"] + p["dev_amp"] * np.cos(2.0 * phw + p["dev_phase"])
               + p.get("dev1_amp", 0.0) * np.cos(phw + p.get("dev1_phase", 0.0)))
        sharp = p["rot_sharpness"]
        flip = np.tanh(sharp * np.sin(phw + p["rot_advance"])) / np.tanh(sharp)
        aoa = np.where(np.sin(phw + p["rot_advance"]) >= 0, p["aoa_mid"],
                       p.get("aoa_up", p["aoa_mid"]))
        psi = 0.5 * np.pi - (0.5 * np.pi - aoa) * flip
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
        pitch = pitch + p.get("pitch_osc", 0.0) * np.sin(2 * np.pi * s / p.get(
            "pitch_osc_period", 1.0)) * g
        yaw = p["yaw_start"] + p["yaw_rate"] * s
        if self.scenario == "escape":
            rise, fall = p["roll_rise"], p["roll_fall"]
            up_ = _smoothstep(s / rise)
            down_ = _smoothstep((s - rise) / fall)
            roll = p["roll_start"] + p["roll_peak"] * (up_ - down_)
        else:
            roll = p["roll_start"] + p["roll_amp"] * np.sin(2 * np.pi * s / p["roll_period"])
        return pos, yaw, pitch, roll

    def leg_state(self, t) -> np.ndarray:
        """0 while the legs stand on the pipette, rising to 1 (tucked for flight) after the
        jump; a small wobble on top."""
        p = self.params
        t = np.asarray(t, dtype=float)
        g = _smoothstep((t - p["t_jump"]) / p.get("leg_time", 0.006))
        return g + 0.08 * np.sin(2 * np.pi * t / p.get("leg_period", 0.02)) * g

    def _wing_quats(self, t, side: str) -> np.ndarray:
        q = wing_quaternion(*self.wing_angles(t, side), side)
        w = self.params[side]
        if "t_raise" not in w:
            return q
        # folded over the abdomen, then raised to the first stroke's start
        g = _smoothstep((np.asarray(t, dtype=float) - w["t_raise"]) / w["raise_time"])
        r0 = Rotation.from_quat(np.broadcast_to(w["q_folded"], q.shape).reshape(-1, 4))
        r1 = Rotation.from_quat(q.reshape(-1, 4))
        rel = (r0.inv() * r1).as_rotvec()
        out = (r0 * Rotation.from_rotvec(rel * np.reshape(g, (-1, 1)))).as_quat()
        return out.reshape(q.shape)

    def poses(self, t) -> np.ndarray:
        """States (..., 15) at times t (s)."""
        t = np.asarray(t, dtype=float)
        pos, yaw, pitch, roll = self.body(t)
        qb = body_quaternion(yaw, pitch, roll)
        qlw = self._wing_quats(t, "left_wing")
        qrw = self._wing_quats(t, "right_wing")
        return make_state(pos, qb, qlw, qrw)


def _wingbeat(rng: np.random.Generator, *, amp_range, aoa_range, asym: float) -> dict:
    """Shared parameters of both wings' beat, before per-wing changes."""
    u = rng.uniform
    shape = rng.choice(["U", "oval", "eight"])
    dev_phase = {"U": u(-0.3, 0.3), "oval": u(-0.6, 0.6), "eight": rng.choice([-1, 1]) *
                 u(1.2, 1.9)}[shape]
    return {
        "amplitude": u(*amp_range) * D2R, "stroke_mean": u(-8.0, 8.0) * D2R,
        "dev_mean": u(-2.0, 8.0) * D2R, "dev_amp": u(6.0, 14.0) * D2R, "dev_phase": dev_phase,
        "dev1_amp": (u(3.0, 8.0) if shape == "oval" else u(0.0, 3.0)) * D2R,
        "dev1_phase": u(-np.pi, np.pi), "deviation_shape": str(shape),
        "aoa_mid": u(*aoa_range) * D2R, "rot_sharpness": u(2.5, 6.0),
        "rot_advance": u(-0.15, 0.3), "triangle": u(0.3, 0.95), "skew": u(-0.25, 0.25),
        "asymmetry": asym,
    }


def _per_wing(sym: dict, rng: np.random.Generator, side_sign: float, asym: float,
              amp_asym=(1.0, 5.0)) -> dict:
    """One wing's beat: the shared one with its own changes; ``side_sign * asym`` says how
    much (and to which side) the wings differ, ``amp_asym`` the half-difference of their
    amplitudes (deg) at full asymmetry."""
    u = rng.uniform
    w = dict(sym)
    w["amplitude"] = sym["amplitude"] + side_sign * asym * u(*amp_asym) * D2R + u(-1, 1) * D2R
    w["stroke_mean"] = sym["stroke_mean"] + u(-3.0, 3.0) * D2R
    w["dev_mean"] = sym["dev_mean"] + side_sign * asym * u(1.0, 5.0) * D2R
    w["aoa_mid"] = sym["aoa_mid"] + u(-4.0, 4.0) * D2R
    w["aoa_up"] = w["aoa_mid"] + u(-8.0, 8.0) * D2R
    w["phase_lag"] = u(-0.06, 0.06)
    return w


def make_trajectory(scenario: str, duration: float, rng: np.random.Generator) -> Trajectory:
    """A random take-off of the given scenario lasting ``duration`` seconds."""
    if scenario not in SCENARIOS:
        raise InputError(f"Expected scenario one of {SCENARIOS}, got {scenario!r}")
    u = rng.uniform
    heading = u(-np.pi, np.pi)
    p: dict = {"duration": float(max(duration, 1e-3)), "heading": heading}
    start = np.array([u(-0.5, 0.5), u(-0.5, 0.5), u(-3.2, -2.4)])
    turn = rng.choice([-1.0, 1.0])  # the side the fly banks or rolls to
    if scenario in ("voluntary", "takeoff"):
        freq = u(200.0, 300.0)
        if scenario == "takeoff":
            first = u(0.0005, 0.003)
            lag = u(1.0, 6.0) * 1e-3  # one wing raised several ms before the other
            times = (first, first + lag) if rng.random() < 0.5 else (first + lag, first)
            raise_time = (u(0.010, 0.020), u(0.010, 0.020))
            t_flap = max(a + b for a, b in zip(times, raise_time, strict=True)) + u(0.0005, 0.002)
        else:
            t_flap = u(0.0005, 0.0025)
        p.update(t_flap=t_flap, freq_start=freq * u(1.0, 1.04), freq_end=freq,
                 freq_tau=0.01, freq_drift=u(-0.03, 0.03))
        p["t_jump"] = p["t_flap"] + u(0.6, 1.0) / freq
        speed, elev = u(60.0, 110.0), u(50.0, 75.0) * D2R
        p.update(jump_tau=u(0.004, 0.008), pitch_start=u(-5.0, 15.0) * D2R,
                 pitch_end=u(35.0, 50.0) * D2R, pitch_time=u(0.015, 0.03),
                 pitch_osc=u(0.0, 6.0) * D2R, pitch_osc_period=u(0.02, 0.05),
                 yaw_start=heading, yaw_rate=u(-6.0, 6.0), roll_start=u(-5.0, 5.0) * D2R,
                 roll_amp=turn * u(3.0, 25.0) * D2R, roll_period=u(0.025, 0.08),
                 bob_amp=u(0.005, 0.02), leg_time=u(0.004, 0.01), leg_period=u(0.01, 0.03))
        asym = u(0.0, 1.0)
        sym = _wingbeat(rng, amp_range=(140.0, 160.0), aoa_range=(35.0, 50.0), asym=asym)
        for side, s in zip(SIDES, (1.0, -1.0), strict=True):
            p[side] = _per_wing(sym, rng, s * turn, asym)
        if scenario == "takeoff":
            for side, t0, dt in zip(SIDES, times, raise_time, strict=True):
                p[side].update(t_raise=t0, raise_time=dt,
                               q_folded=folded_wing_quaternion(
                                   side, u(8.0, 20.0) * D2R, u(2.0, 8.0) * D2R).tolist())
    else:
        p.update(t_jump=u(0.0, 0.001), freq_start=u(295.0, 305.0), freq_end=u(220.0, 270.0),
                 freq_tau=u(0.008, 0.015), freq_drift=0.0)
        p["t_flap"] = p["t_jump"] + u(0.0005, 0.0015)
        speed, elev = u(100.0, 150.0), u(40.0, 70.0) * D2R
        p.update(jump_tau=u(0.002, 0.004), pitch_start=u(-5.0, 15.0) * D2R,
                 pitch_end=u(20.0, 60.0) * D2R, pitch_time=u(0.008, 0.025),
                 pitch_osc=u(0.0, 10.0) * D2R, pitch_osc_period=u(0.015, 0.04),
                 yaw_start=heading, yaw_rate=u(-10.0, 10.0), roll_start=u(-5.0, 5.0) * D2R,
                 roll_peak=turn * u(50.0, 90.0) * D2R, roll_rise=u(0.012, 0.02),
                 roll_fall=u(0.015, 0.025), bob_amp=u(0.01, 0.03), leg_time=u(0.002, 0.005),
                 leg_period=u(0.01, 0.03))
        sym = _wingbeat(rng, amp_range=(140.0, 160.0), aoa_range=(35.0, 50.0), asym=1.0)
        for side, s in zip(SIDES, (1.0, -1.0), strict=True):
            p[side] = _per_wing(sym, rng, s * turn, 1.0, amp_asym=(5.0, 9.0))
    for side in SIDES:  # keep the stroke inside +-88 deg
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
    from ..shape_fit import reshape, scale_wings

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
