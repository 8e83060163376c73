"""Kinematics smoothing, stroke tables, evaluation and the figures (seeded, no tracking)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from scipy.optimize import brentq

from flytrack.analysis import read_strokes, read_track, run_kinematics
from flytrack.errors import RecordingError
from flytrack.evaluate import evaluate_track, write_evaluation
from flytrack.io import POSE_COLUMNS, write_table
from flytrack.kinematics import (
    body_angles,
    body_quaternion,
    pose_kinematics,
    smooth_poses,
    smooth_series,
    wing_quaternion,
)
from flytrack.model import FlyModel, FlyShape, make_state
from flytrack.strokes import find_reversals, stroke_table
from flytrack.synth import make_trajectory
from flytrack.track import TrackResult
from flytrack.track_output import write_track

from helpers import run_cli

FPS = 6000.0


def _generator_reversal(traj, side, t_guess, k):
    """Time of the generator's dorsal reversal number k (phase + lag = 2 pi k) near t_guess."""
    lag = traj.params[f"{side}_wing"]["phase_lag"]
    return brentq(lambda t: traj._phase(t) + lag - 2 * np.pi * k, t_guess - 0.002,
                  t_guess + 0.002)


@pytest.mark.parametrize("scenario,seed", [("voluntary", 71), ("escape", 72)])
def test_strokes_of_truth_kinematics_match_the_generator(scenario, seed):
    n = 360
    traj = make_trajectory(scenario, n / FPS, np.random.default_rng(seed))
    kin = pose_kinematics(traj.poses(np.arange(n) / FPS), FPS)
    rows = stroke_table(kin, FPS)
    assert len(rows) >= 2 * 10  # ten or more strokes of each wing in 60 ms
    checked = 0
    for r in rows:
        side = r["wing"]
        k = round((traj._phase(r["start_s"]) + traj.params[f"{side}_wing"]["phase_lag"])
                  / (2 * np.pi))
        if k < 1:  # the first stroke starts from rest: not a reversal of the phase
            continue
        t0 = _generator_reversal(traj, side, r["start_s"], k)
        t1 = _generator_reversal(traj, side, r["end_s"], k + 1)
        assert abs(r["start_s"] - t0) * FPS < 1.0 and abs(r["end_s"] - t1) * FPS < 1.0
        assert abs(r["frequency_hz"] - 1.0 / (t1 - t0)) < 1.0
        amp = np.degrees(traj.params[f"{side}_wing"]["amplitude"])
        assert abs(r["amplitude_deg"] - amp) < 0.5
        checked += 1
    assert checked >= 18
    # left and right strokes are paired and share their number and differences
    pairs = {}
    for r in rows:
        pairs.setdefault(r["stroke"], []).append(r)
    both = [p for p in pairs.values() if len(p) == 2]
    assert len(both) >= 9
    for a, b in both:
        assert a["wing"] != b["wing"]
        assert a["amplitude_lr_diff_deg"] == b["amplitude_lr_diff_deg"]
        assert 0 < a["dorsal_wing_angle_min_deg"] < 180


def test_the_flap_onset_from_rest_starts_the_first_stroke():
    traj = make_trajectory("voluntary", 0.03, np.random.default_rng(73))
    kin = pose_kinematics(traj.poses(np.arange(180) / FPS), FPS)
    first = min(r["start_s"] for r in stroke_table(kin, FPS))
    assert abs(first - traj.params["t_flap"]) * FPS < 1.0


def test_reversals_alternate_and_ignore_small_wiggles():
    t = np.arange(600) / FPS
    x = 70 * np.sin(2 * np.pi * 200 * t) + 3 * np.sin(2 * np.pi * 1900 * t)
    rev = find_reversals(x)
    assert np.all(np.diff(rev.kind) != 0)
    assert len(rev.index) in (39, 40, 41)  # 20 beats: two reversals each
    assert len(find_reversals(5 * np.sin(2 * np.pi * 200 * t)).index) == 0  # wings not flapping


def test_smoothing_has_zero_phase_lag():
    rng = np.random.default_rng(74)
    t = np.arange(1200) / FPS
    clean = 60 * np.sin(2 * np.pi * 230 * t + 0.4)
    noisy = clean + rng.normal(0, 2.0, t.shape)
    sm = smooth_series(noisy, FPS, 1000.0)
    inner = slice(100, -100)
    lags = np.arange(-5, 6)
    xc = [np.dot(np.roll(sm, k)[inner], clean[inner]) for k in lags]
    assert lags[int(np.argmax(xc))] == 0
    # fitted phase of the smoothed sinusoid equals the true one
    A = np.column_stack([np.sin(2 * np.pi * 230 * t), np.cos(2 * np.pi * 230 * t)])
    a, b = np.linalg.lstsq(A[inner], sm[inner], rcond=None)[0]
    assert abs(np.arctan2(b, a) - 0.4) < 0.005
    assert np.sqrt(np.mean((sm - clean)[inner] ** 2)) < 0.6 * 2.0


def _poses(n, yaw, pitch=0.1, roll=0.05, theta=None):
    t = np.arange(n) / FPS
    theta = 1.2 * np.sin(2 * np.pi * 220 * t) if theta is None else theta
    qb = body_quaternion(*np.broadcast_arrays(yaw, pitch, roll, t)[:3])
    ql = wing_quaternion(theta, 0.1 * np.cos(4 * np.pi * 220 * t), 0.7, "left_wing")
    qr = wing_quaternion(theta, 0.1 * np.cos(4 * np.pi * 220 * t), 0.7, "right_wing")
    return make_state(np.column_stack([t * 50, t * 0, t * 80]), qb, ql, qr)


def test_smoothing_goes_through_a_quaternion_sign_flip_and_a_yaw_wrap():
    n = 400
    yaw = np.deg2rad(170 + 20 * np.arange(n) / n)  # through +180 deg
    P = _poses(n, yaw)
    P[n // 2:, 3:7] *= -1  # the same rotations, the other sign
    P[::7, 7:11] *= -1
    S = smooth_poses(P, FPS)
    ypr = np.degrees(body_angles(S[:, 3:7]))
    err = (ypr[:, 0] - np.degrees(yaw) + 180) % 360 - 180
    assert np.max(np.abs(err)) < 0.05
    kin_s, kin_t = pose_kinematics(S, FPS), pose_kinematics(_poses(n, yaw), FPS)
    assert np.max(np.abs(kin_s["left_stroke_deg"] - kin_t["left_stroke_deg"])[20:-20]) < 0.5


def test_gaps_stay_gaps_and_short_runs_are_said():
    P = _poses(300, 0.3)
    P[100:110] = np.nan
    P[200:215] = np.nan
    P[230:232] = np.nan  # leaves 15 frames between gaps: too few for the filter
    with pytest.warns(UserWarning, match="shorter than"):
        S = smooth_poses(P, FPS)
    assert np.all(np.isnan(S[100:110])) and np.all(np.isnan(S[200:215]))
    assert np.all(np.isfinite(S[:100])) and np.all(np.isfinite(S[232:]))
    assert np.allclose(S[215:230], P[215:230])  # the short run is left as it was
    # next to a gap the filter uses no value from across it
    Q = P.copy()
    Q[110:200, :3] += 5.0
    with pytest.warns(UserWarning, match="shorter than"):
        S2 = smooth_poses(Q, FPS)
    assert np.allclose(S2[:100], S[:100]) and np.allclose(S2[232:], S[232:])
    with pytest.warns(UserWarning, match="Nyquist"):
        smooth_series(np.zeros(100), 1500.0, 1000.0)


def _fake_track(tmp_path, states, *, status=None, name="trk"):
    """A track folder written by write_track from known poses (no tracking)."""
    n = len(states)
    result = TrackResult(
        frames=np.arange(n), fps=FPS, state=states, covariance=np.zeros((n, 15, 15)),
        residual_px=np.zeros(n), correspondences=np.zeros((n, 3), int), iou=np.ones((n, 3)),
        status=status or ["ok"] * n, iterations=np.ones(n, int), used_prior=np.zeros(n, bool),
        shape=FlyShape(), camera_names=["a", "b", "c"], timing={})
    out = tmp_path / name
    write_track(result, out)
    return out


def test_track_outputs_kinematics_strokes_and_summary(tmp_path):
    traj = make_trajectory("voluntary", 0.04, np.random.default_rng(75))
    states = traj.poses(np.arange(240) / FPS)
    status = ["ok"] * 240
    for k in range(120, 126):
        status[k] = "lost"
    out = _fake_track(tmp_path, states, status=status)
    with (out / "kinematics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 240 and rows[122]["left_stroke_deg"] == "nan"  # a gap, kept a gap
    strokes = read_strokes(out / "strokes.csv")
    assert strokes and all(not (r["start_frame"] < 122 < r["end_frame"]) for r in strokes)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["lost_frames"] == 6
    f = np.degrees(traj.params["left_wing"]["amplitude"])
    assert abs(summary["stroke_amplitude_deg"] - f) < 3.0
    assert 200 < summary["wingbeat_frequency_hz"] < 290
    import h5py

    with h5py.File(out / "kinematics.h5") as f:
        assert f["kinematics/left_stroke_deg"].attrs["unit"] == "degree"
        assert f["strokes/frequency_hz"].attrs["unit"] == "hertz"
        assert len(f["strokes/wing"]) == len(strokes)
        assert len(json.loads(f.attrs["inputs_sha256"])["pose.csv"]) == 64
        assert f.attrs["flytrack_version"]
    # a second run keeps the outputs unless asked
    with pytest.raises(Exception, match="already holds kinematics.csv"):
        run_kinematics(out)
    s2 = run_kinematics(out, overwrite=True, wing_cutoff_hz=800.0)
    assert s2["smoothing"]["wing_cutoff_hz"] == 800.0


def test_fewer_frames_than_a_wingbeat_and_bad_pose_files(tmp_path):
    traj = make_trajectory("voluntary", 0.01, np.random.default_rng(76))
    out = _fake_track(tmp_path, traj.poses(np.arange(12) / FPS), name="short")
    summary = json.loads((out / "summary.json").read_text())
    assert any("no complete wingbeat" in w for w in summary["warnings"])
    assert any("unsmoothed" in w for w in summary["warnings"])
    assert read_strokes(out / "strokes.csv") == []
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "pose.csv").write_text("frame,time_s,x,y,z\n0,0,1,2,3\n")
    with pytest.raises(RecordingError, match="missing column 'qb_x'"):
        read_track(bad)
    (bad / "pose.csv").write_text(",".join(POSE_COLUMNS) + "\n" + "3,0" + ",0" * 15 + "\n"
                                  + "2,0" + ",0" * 15 + "\n")
    with pytest.raises(RecordingError, match="frames must increase"):
        read_track(bad)
    with pytest.raises(RecordingError, match="no such file"):
        read_track(tmp_path / "nothing")


def test_evaluate_against_poses_kinematics_and_dltdv_landmarks(tmp_path):
    traj = make_trajectory("voluntary", 0.04, np.random.default_rng(77))
    truth = traj.poses(np.arange(240) / FPS)
    ref = tmp_path / "truth.csv"
    t = np.arange(240) / FPS
    write_table(ref, POSE_COLUMNS, {c: (np.arange(240) if c == "frame" else t if c == "time_s"
                                        else truth[:, i - 2]) for i, c in enumerate(POSE_COLUMNS)})
    est = truth.copy()
    est[:, 0] += 0.025  # 1 % of the body length
    out = _fake_track(tmp_path, est)
    table, err, kind = evaluate_track(out, ref)
    assert kind == "poses" and abs(table["position_pct_bl"] - 1.0) < 0.05
    assert table["roll"] < 0.5 and table["stroke"] < 1.0
    # a DLTdv xyzpts file of the six landmarks, one row a frame, NaN where not digitized
    lm = FlyModel(FlyShape()).landmarks(truth)
    names = ("head", "tail", "left_hinge", "left_tip", "right_hinge", "right_tip")
    cols = [f"pt{i + 1}_{a}" for i in range(6) for a in "XYZ"]
    data = {f"pt{i + 1}_{a}": lm[n][:, j] for i, n in enumerate(names)
            for j, a in enumerate("XYZ")}
    data["pt4_X"] = data["pt4_X"].copy()
    data["pt4_X"][50:60] = np.nan
    xyz = tmp_path / "manual_xyzpts.csv"
    write_table(xyz, cols, data)
    table2, err2, kind2 = evaluate_track(out, xyz)
    assert kind2 == "landmarks" and not np.isfinite(table2["aoa"])
    assert abs(table2["position_pct_bl"] - 1.0) < 0.1
    assert np.all(np.isnan(err2["left_stroke_deg"][50:60]))
    assert table2["stroke"] < 1.0 and table2["yaw"] < 0.5
    res = write_evaluation(out, ref)
    assert res == evaluate_track(out, ref)[0]
    for name in ("errors.csv", "errors.png", "evaluation.json"):
        assert (out / name).stat().st_size > 0
    with pytest.raises(RecordingError, match="not a reference"):
        (tmp_path / "junk.csv").write_text("a,b\n1,2\n")
        evaluate_track(out, tmp_path / "junk.csv")


def test_cli_kinematics_evaluate_and_plot(tmp_path, capsys):
    from flytrack.evaluate import evaluate_against_truth

    flights = []
    for i, seed in enumerate((78, 79)):
        traj = make_trajectory("voluntary", 0.03, np.random.default_rng(seed))
        truth = traj.poses(np.arange(180) / FPS)
        ref = tmp_path / f"truth{i}.csv"
        t = np.arange(180) / FPS
        write_table(ref, POSE_COLUMNS, {c: (np.arange(180) if c == "frame" else t
                                            if c == "time_s" else truth[:, j - 2])
                                        for j, c in enumerate(POSE_COLUMNS)})
        est = truth.copy()
        est[:, 7:11] = wing_quaternion(*(np.radians([10.0, 2.0, 40.0])), "left_wing")
        flights.append(_fake_track(tmp_path, est if i == 0 else truth, name=f"trk{i}"))
    out = flights[0]
    code, stdout, err = run_cli(["kinematics", str(out), "--overwrite"], capsys)
    assert code == 0, err
    assert "strokes, wingbeat" in stdout
    code, stdout, err = run_cli(["evaluate", str(out), "--truth", str(tmp_path / "truth0.csv")],
                             capsys)
    assert code == 0, err
    table = evaluate_against_truth(out, tmp_path / "truth0.csv")
    line = next(x for x in stdout.splitlines() if x.startswith("stroke position"))
    assert float(line.split()[3]) == pytest.approx(table["stroke"], abs=0.006)
    assert table["stroke"] > 5  # the left wing was held still: a large error, reported
    code, _, err = run_cli(["evaluate", str(out), "--truth", str(tmp_path / "truth0.csv")], capsys)
    assert code == 2 and "already holds errors.csv" in err and err.count("\n") == 1
    code, stdout, err = run_cli(["plot", str(flights[1])], capsys)
    assert code == 0, err
    assert (flights[1] / "flight.png").stat().st_size > 10000
    assert (flights[1] / "flight.pdf").stat().st_size > 10000
    code, _, err = run_cli(["plot", str(flights[1])], capsys)
    assert code == 2 and "already exists" in err
    code, _, err = run_cli(["plot", *map(str, flights), "-o", str(tmp_path / "cmp")], capsys)
    assert code == 0, err
    assert (tmp_path / "cmp.png").exists() and (tmp_path / "cmp.pdf").exists()
    code, _, err = run_cli(["plot", str(tmp_path)], capsys)
    assert code == 2 and "no kinematics.csv" in err
    code, _, err = run_cli(["plot", str(flights[1]), "--strokes", "a,b", "--overwrite"], capsys)
    assert code == 2 and "--strokes" in err
