"""Synthetic recordings: trajectories with the generator's parameters, files, images."""

from __future__ import annotations

import csv
import json

import h5py
import numpy as np
import pytest

from flytrack.camera import triangulate
from flytrack.io import load_recording
from flytrack.kinematics import pose_kinematics
from flytrack.synth import (
    LABEL_BITS,
    POSE_COLUMNS,
    SynthConfig,
    make_trajectory,
    stroke_frequency,
    synthesize,
)

FPS = 6000.0


def _peaks(y, sign):
    """Sub-frame positions and values of local maxima of sign*y (parabolic interpolation)."""
    y = sign * np.asarray(y)
    i = np.flatnonzero((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:])) + 1
    a, b, c = y[i - 1], y[i], y[i + 1]
    den = a - 2 * b + c
    off = np.where(den != 0, 0.5 * (a - c) / den, 0.0)
    return i + off, sign * (b - 0.25 * (a - c) * off)


def _strokes(stroke_deg):
    t_max, v_max = _peaks(stroke_deg, 1)
    t_min, v_min = _peaks(stroke_deg, -1)
    return t_max, v_max, t_min, v_min


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_voluntary_truth_has_the_generators_frequency_and_amplitude(seed):
    rng = np.random.default_rng(seed)
    traj = make_trajectory("voluntary", 0.05, rng)
    t = np.arange(300) / FPS
    kin = pose_kinematics(traj.poses(t), FPS)
    for prefix, side in (("left", "left_wing"), ("right", "right_wing")):
        p = traj.params[side]
        t_max, v_max, t_min, v_min = _strokes(kin[f"{prefix}_stroke_deg"])
        assert len(t_min) >= 8
        # ventral (max) and dorsal (min) reversals: amplitude within 0.5 deg of the generator's
        amp = np.rad2deg(p["amplitude"])
        assert 140 - 2.5 <= amp <= 160 + 2.5
        mean = np.rad2deg(p["stroke_mean"])
        assert np.allclose(v_max, mean + amp / 2, atol=0.5)
        assert np.allclose(v_min[1:], mean - amp / 2, atol=0.5)
        # wingbeat frequency from successive dorsal reversals, within 1 Hz (the first
        # reversal ends the wings' hold, so its interval is not a wingbeat)
        f_est = FPS / np.diff(t_min[1:])
        f_true = stroke_frequency(traj, (t_min[2:] + t_min[1:-1]) / 2 / FPS)
        assert np.allclose(f_est, f_true, atol=1.0)
        assert np.all((f_true > 195) & (f_true < 315))
        # angle of attack near 40 deg mid-stroke
        aoa = kin[f"{prefix}_aoa_deg"]
        centred = kin[f"{prefix}_stroke_deg"] - mean
        mid = np.flatnonzero(np.sign(centred[1:]) != np.sign(centred[:-1]))  # mid-strokes
        mid = mid[mid > t_min[0]]
        mid_aoa = aoa[mid]
        # (the deviation adds to the direction of motion, so not exactly the rotation)
        assert np.nanmedian(mid_aoa) == pytest.approx(np.rad2deg(p["aoa_mid"]), abs=10)
        assert 30 < np.nanmedian(mid_aoa) < 55
        # the deviation traces the generator's shape: a U is higher at both reversals than
        # mid-stroke; a figure-eight's two mid-strokes differ (up in one, down in the other)
        dev = kin[f"{prefix}_deviation_deg"]
        rev = np.round(t_min[1:]).astype(int)
        if p["deviation_shape"] == "U":
            assert np.mean(dev[rev]) > np.mean(dev[mid]) + 5
        elif p["deviation_shape"] == "eight":
            rate = np.gradient(kin[f"{prefix}_stroke_deg"])[mid]
            assert abs(np.mean(dev[mid][rate > 0]) - np.mean(dev[mid][rate < 0])) > 5
    # the body climbs and pitches up
    assert kin["z"][-1] - kin["z"][0] > 1.0
    assert kin["body_pitch_deg"][-1] > kin["body_pitch_deg"][0] + 15


def test_escape_rolls_fast_starts_near_300_hz_and_is_asymmetric():
    traj = make_trajectory("escape", 0.05, np.random.default_rng(5))
    t = np.arange(300) / FPS
    kin = pose_kinematics(traj.poses(t), FPS)
    roll_rate = np.gradient(np.unwrap(np.deg2rad(kin["body_roll_deg"]))) * FPS
    assert np.rad2deg(np.abs(roll_rate).max()) > 2000
    assert stroke_frequency(traj, traj.params["t_flap"] + 1e-4) > 290
    amp_l = traj.params["left_wing"]["amplitude"]
    amp_r = traj.params["right_wing"]["amplitude"]
    assert abs(np.rad2deg(amp_l - amp_r)) > 7


def test_synth_files_follow_design_md(small_recording_master):
    rec_dir = small_recording_master
    rec = load_recording(rec_dir)
    assert rec.n_frames == 24 and len(rec.cameras) == 3 and rec.fps == 6000.0
    assert rec.frames[0].shape == (128, 128) and rec.frames[0].dtype == np.uint8
    with open(rec_dir / "truth.csv") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == POSE_COLUMNS and len(rows) == 25
    with open(rec_dir / "truth_kinematics.csv") as fh:
        header = next(csv.reader(fh))
    assert header[:5] == ["frame", "time_s", "x", "y", "z"] and len(header) == 14
    # the init points are the true landmarks with about a pixel of click noise
    names = list(rec.init_points)
    px = np.stack([rec.init_points[n] for n in names], axis=1)
    X, err = triangulate(rec.cameras, px)
    assert np.all(err < 3.0)
    meta = json.loads((rec_dir / "synth.json").read_text())
    assert meta["config"]["seed"] == 11
    with h5py.File(rec_dir / "truth_masks.h5") as f:
        assert f["cam1"].shape == (24, 128, 128)


def test_images_are_back_lit_shadows(small_recording_master):
    rec = load_recording(small_recording_master)
    with h5py.File(small_recording_master / "truth_masks.h5") as f:
        labels = f["cam2"][10]
    img = rec.frame(1, 10)
    bg = rec.background(1)
    body = (labels & LABEL_BITS["body"]) > 0
    wing = ((labels & (LABEL_BITS["left_wing"] | LABEL_BITS["right_wing"])) > 0) & ~body
    empty = labels == 0
    assert body.sum() > 50 and wing.sum() > 20
    assert np.median(img[body]) < 0.35 * np.median(bg[body])  # opaque body
    ratio = np.median(img[wing]) / np.median(bg[wing])
    assert 0.45 < ratio < 0.85  # translucent wings
    assert np.abs(img[empty] - bg[empty]).mean() < 0.03  # elsewhere the background


def test_synth_is_deterministic_per_seed(tmp_path):
    cfg = SynthConfig(frames=3, size=64, fly_px=25.0, seed=4, masks=False)
    a = synthesize(tmp_path / "a", cfg)
    b = synthesize(tmp_path / "b", cfg)
    c = synthesize(tmp_path / "c", SynthConfig(frames=3, size=64, fly_px=25.0, seed=5,
                                                masks=False))
    assert (a / "truth.csv").read_text() == (b / "truth.csv").read_text()
    assert (a / "cam1" / "000002.png").read_bytes() == (b / "cam1" / "000002.png").read_bytes()
    assert (a / "truth.csv").read_text() != (c / "truth.csv").read_text()


def test_synth_options(tmp_path):
    cfg = SynthConfig(scenario="escape", frames=2, size=80, cameras=4, fps=3000.0,
                      fly_px=30.0, noise=0.0, motion_blur=False, defocus=False, masks=False)
    rec = load_recording(synthesize(tmp_path / "r", cfg))
    assert len(rec.cameras) == 4 and rec.fps == 3000.0 and rec.frames[0].shape == (80, 80)
    assert not (tmp_path / "r" / "truth_masks.h5").exists()


def test_synth_keeps_an_existing_output(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    from flytrack.errors import OutputExistsError

    with pytest.raises(OutputExistsError, match="already exists"):
        synthesize(out, SynthConfig(frames=1, size=64, fly_px=20.0))
    assert (out / "mine.txt").read_text() == "keep"
    synthesize(out, SynthConfig(frames=1, size=64, fly_px=20.0), overwrite=True)
    assert not (out / "mine.txt").exists() and (out / "recording.toml").exists()


@pytest.mark.parametrize(("kw", "msg"), [({"cameras": 5}, "2 to 4 cameras"),
                                          ({"scenario": "hover"}, "scenario one of"),
                                          ({"size": 8}, "image size"),
                                          ({"shutter_s": -5e-6}, "shutter"),
                                          ({"noise": 0.7}, "noise from 0 to 0.5")])
def test_synth_config_validation(kw, msg):
    from flytrack.errors import InputError

    with pytest.raises(InputError, match=msg):
        SynthConfig(**kw)


def test_truth_kinematics_file_has_the_generators_frequency_and_amplitude(tmp_path):
    cfg = SynthConfig(frames=150, size=48, fly_px=16.0, seed=21, masks=False)
    rec = synthesize(tmp_path / "r", cfg)
    meta = json.loads((rec / "synth.json").read_text())
    kin = np.genfromtxt(rec / "truth_kinematics.csv", delimiter=",", names=True)
    traj = meta["trajectory"]
    for prefix in ("left", "right"):
        _, v_max, t_min, v_min = _strokes(kin[f"{prefix}_stroke_deg"])
        amp = np.rad2deg(traj[f"{prefix}_wing"]["amplitude"])
        assert np.allclose(v_max[1:-1] - v_min[1:len(v_max) - 1], amp, atol=0.5)
        f_est = np.mean(FPS / np.diff(t_min))
        assert f_est == pytest.approx(meta["wingbeat_frequency_hz"], abs=1.0)
