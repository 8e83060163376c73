"""Per-part quality statuses: a wrong wing flagged on that wing alone, the rules' logic, and
the flags carried into kinematics.csv and strokes.csv."""

from __future__ import annotations

import csv
import json

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from flytrack.io import POSE_COLUMNS, load_recording, read_csv_columns
from flytrack.kinematics import wing_angles, wing_quaternion
from flytrack.model import FlyShape
from flytrack.quality import (
    EVIDENCE,
    PART_STATUS_COLUMNS,
    QualityConfig,
    cut_parts,
    flag_cut,
    judge_poses,
    part_statuses,
    seen_too_little,
    tracking_rules,
)

from helpers import run_cli


def _truth(rec_dir):
    cols = read_csv_columns(rec_dir / "truth.csv", POSE_COLUMNS, what="truth")
    return np.column_stack([cols[c] for c in POSE_COLUMNS[2:]])


def _shape(rec_dir):
    return FlyShape(**json.loads((rec_dir / "synth.json").read_text())["shape"])


def test_a_wrong_wing_held_fixed_is_flagged_on_that_wing_alone(small_recording_master):
    rec_dir = small_recording_master
    rec = load_recording(rec_dir)
    truth = _truth(rec_dir)[:12]
    shape = _shape(rec_dir)
    right = judge_poses(rec, range(12), truth, shape)
    assert right["status"] == ["ok"] * 12
    wrong = truth.copy()
    a = wing_angles(truth[0, 7:11], "left_wing")
    wrong[:, 7:11] = wing_quaternion(a[0] + np.deg2rad(70.0), a[1], a[2], "left_wing")
    j = judge_poses(rec, range(12), wrong, shape)
    # the real wing beats through the fixed one now and then: clearly wrong where > 40 deg off
    t, w = wing_angles(truth[:, 7:11], "left_wing"), wing_angles(wrong[:, 7:11], "left_wing")
    off = np.rad2deg(np.max(np.abs(t[:, :2] - w[:, :2]), axis=1)) > 40.0
    assert off.sum() >= 6
    assert all(s == "poor_fit" for s, o in zip(j["left_wing_status"], off, strict=True) if o)
    assert j["right_wing_status"] == ["ok"] * 12
    assert j["body_status"] == ["ok"] * 12
    assert all(s == "poor_fit" for s, p in zip(j["status"], j["left_wing_status"],
                                              strict=True) if p != "ok")


def _evidence(n, **values):
    ev = {k: np.full(n, np.nan) for k in EVIDENCE}
    for k, v in values.items():
        ev[k] = np.asarray(v, float)
    return ev


def test_missing_evidence_flags_nothing_and_unfitted_frames_keep_their_status():
    out = part_statuses(_evidence(3), ["fitted", "predicted", "lost"])
    assert out["status"] == ["ok", "predicted", "lost"]
    assert out["left_wing_status"] == ["ok", "predicted", "lost"]


def test_uncovered_appendage_flags_the_wing_that_explains_less():
    ev = _evidence(1, uncovered=[0.6], left_wing_precision=[0.95],
                   right_wing_precision=[0.85])
    out = part_statuses(ev, ["fitted"])
    assert out["right_wing_status"] == ["poor_fit"] and out["left_wing_status"] == ["ok"]
    assert out["body_status"] == ["ok"]  # 0.6 is not above the body's bound
    ev["uncovered"] = np.array([0.7])
    assert part_statuses(ev, ["fitted"])["body_status"] == ["poor_fit"]


def test_a_wing_turning_faster_than_a_wing_can_is_flagged():
    ev = _evidence(2, left_wing_speed_deg_s=[3e5, 1e6])
    out = part_statuses(ev, ["fitted", "fitted"])
    assert out["left_wing_status"] == ["ok", "poor_fit"]
    assert out["right_wing_status"] == ["ok", "ok"]


def test_a_frame_seen_in_fewer_views_than_three_flags_its_wings():
    from flytrack.quality import frame_evidence
    from flytrack.register import Correspondences

    ev = _evidence(3, views_short=[0.0, 1.0, 0.0])
    out = part_statuses(ev, ["fitted"] * 3)
    assert out["left_wing_status"] == out["right_wing_status"] == ["ok", "poor_fit", "ok"]
    assert out["status"] == ["ok", "poor_fit", "ok"]
    assert out["body_status"] == ["ok", "poor_fit", "ok"]  # both wings in doubt
    off = part_statuses(ev, ["fitted"] * 3, QualityConfig(flag_views_short=False))
    assert off["status"] == ["ok"] * 3

    # counted from the views that have the fly: three of four, two of three, two of two
    class T:
        fg = body = np.zeros((4, 4), np.float32)

    m = {p: np.zeros((4, 4), bool) for p in ("body", "head", "left_wing", "right_wing")}
    x = np.r_[np.zeros(3), 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1]
    for masks, short in (([m, m, m, None], 0.0), ([m, m, None], 1.0), ([m, m], 0.0)):
        targets = [T() if v is not None else None for v in masks]
        e = frame_evidence(x, None, 1e-3, targets, masks, Correspondences.empty(), 40)
        assert e["views_short"] == short


@given(st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1),
                          st.floats(0, 1e6), st.floats(0, 10)), min_size=1, max_size=20))
def test_a_frame_is_ok_exactly_when_every_part_is(rows):
    a = np.array(rows, float)
    ev = _evidence(len(a), left_wing_precision=a[:, 0], right_wing_precision=a[:, 1],
                   uncovered=a[:, 2], right_wing_speed_deg_s=a[:, 3],
                   left_wing_edges=a[:, 4] / 10)
    out = part_statuses(ev, ["fitted"] * len(a))
    for i, s in enumerate(out["status"]):
        assert (s == "ok") == all(out[c][i] == "ok" for c in PART_STATUS_COLUMNS)
        if out["left_wing_status"][i] == "poor_fit" and out["right_wing_status"][i] == \
                "poor_fit":
            assert out["body_status"][i] == "poor_fit"


def _rows(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_flagged_frames_are_marked_in_kinematics_and_strokes(tmp_path, capsys):
    from flytrack.synth import make_trajectory

    fps, n, flagged = 6000.0, 150, 60
    traj = make_trajectory("voluntary", n / fps, np.random.default_rng(3))
    t = np.arange(n) / fps
    state = np.asarray(traj.poses(t))
    out = tmp_path / "trk"
    out.mkdir()
    header = list(POSE_COLUMNS) + ["residual_px", "status", *PART_STATUS_COLUMNS]
    with (out / "pose.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for k in range(n):
            bad = k == flagged
            w.writerow([k, t[k], *state[k], 1.0, "poor_fit" if bad else "ok", "ok",
                        "poor_fit" if bad else "ok", "ok"])
    code, _, err = run_cli(["kinematics", str(out)], capsys)
    assert code == 0, err
    kin = _rows(out / "kinematics.csv")
    assert [r["quality"] for r in kin] == ["left_wing" if i == flagged else "ok"
                                           for i in range(n)]
    strokes = _rows(out / "strokes.csv")
    assert any(int(s["start_frame"]) <= flagged <= int(s["end_frame"]) for s in strokes)
    for s in strokes:
        inside = int(s["start_frame"]) <= flagged <= int(s["end_frame"])
        assert int(s["flagged_frames"]) == (1 if inside and s["wing"] == "left" else 0), s
    assert json.loads((out / "summary.json").read_text())["flagged_frames"] == 1


def test_a_part_the_border_cuts_in_two_views_is_flagged():
    from flytrack.model import FlyModel
    from flytrack.quality import views_cut

    from helpers import make_rig3

    cams = make_rig3()  # about 10 px a mm at the origin; cameras 1 and 3 see x across,
    # camera 2 looks along it
    model = FlyModel(FlyShape())
    x = np.r_[np.zeros(3), 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1]
    assert views_cut(model, x, cams, 2.0) == {"body": 0, "left_wing": 0, "right_wing": 0}
    edge = x.copy()
    edge[0] = 33.0  # across the border of the images of cameras 1 and 3
    assert views_cut(model, edge, cams, 2.0) == {"body": 2, "left_wing": 2, "right_wing": 2}
    # inside the image but within the margin of its border: not whole either
    near = x.copy()
    near[0] = 24.0
    assert views_cut(model, near, cams, 40.0)["body"] > views_cut(model, near, cams, 0.0)["body"]

    ev = _evidence(4, left_wing_views_cut=[0, 2, 1, 0], body_views_cut=[0, 0, 0, 3])
    out = part_statuses(ev, ["fitted"] * 4)
    assert out["left_wing_status"] == ["ok", "poor_fit", "ok", "ok"]
    assert out["right_wing_status"] == ["ok"] * 4
    assert out["body_status"] == ["ok", "ok", "ok", "poor_fit"]
    assert out["status"] == ["ok", "poor_fit", "ok", "poor_fit"]
    for never in (QualityConfig(max_views_cut=None), tracking_rules(QualityConfig())):
        assert part_statuses(ev, ["fitted"] * 4, never)["status"] == ["ok"] * 4
    # the result's flags: the cut parts flagged, the body too where both wings are, a pose
    # set by hand and a frame not fitted kept
    ev = _evidence(4, left_wing_views_cut=[2, 2, 2, 0], right_wing_views_cut=[2, 0, 2, 0])
    parts = {c: ["ok"] * 4 for c in PART_STATUS_COLUMNS}
    parts["body_status"][3] = "predicted"
    flagged, status = flag_cut(ev, parts, ["ok", "ok", "ok", "predicted"], QualityConfig(),
                               keep=[2])
    assert status == ["poor_fit", "poor_fit", "ok", "predicted"]
    assert flagged["body_status"] == ["poor_fit", "ok", "ok", "predicted"]
    assert flagged["left_wing_status"] == ["poor_fit", "poor_fit", "ok", "ok"]
    assert flagged["right_wing_status"] == ["poor_fit", "ok", "ok", "ok"]


@given(st.lists(st.integers(0, 4), min_size=3, max_size=3), st.one_of(st.none(), st.integers(0, 3)))
def test_a_part_is_seen_too_little_by_one_rule_frame_by_frame_and_over_a_track(counts, limit):
    cut = dict(zip(("body", "left_wing", "right_wing"), counts, strict=True))
    parts = seen_too_little(cut, limit)
    # the same rule as the track's evidence is judged by
    evidence = {f"{p}_views_cut": np.array([float(n)]) for p, n in cut.items()}
    over = cut_parts(evidence, 1, QualityConfig(max_views_cut=limit))
    assert parts == {p for p, v in over.items() if v[0]}
    assert parts == (set() if limit is None else {p for p, n in cut.items() if n > limit})
