"""NWB export: a file that nwbinspector passes and that reads back to the track's numbers."""

from __future__ import annotations

import numpy as np
import pytest

from flytrack.analysis import read_track
from flytrack.evaluate import read_kinematics
from flytrack.model import LANDMARKS, FlyModel

from helpers import run_cli as run


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    from flytrack.cli import main
    from flytrack.synth import SynthConfig, synthesize

    base = tmp_path_factory.mktemp("nwb")
    rec = synthesize(base / "rec", SynthConfig(frames=10, size=128, fly_px=40.0, seed=17,
                                               masks=False))
    main(["track", str(rec), "-o", str(base / "track")])
    assert (base / "track" / "pose.csv").exists()
    return rec, base / "track"


def test_export_passes_nwbinspector_and_reads_back(tracked, tmp_path, capsys):
    from nwbinspector import Importance, inspect_nwbfile
    from pynwb import NWBHDF5IO

    rec, track = tracked
    path = tmp_path / "fly.nwb"
    code, out, err = run(["export", str(track), "--nwb", str(path), "--subject-id", "f7",
                          "--subject-age", "P3D", "--subject-sex", "F"], capsys)
    assert code == 0, err
    bad = [m for m in inspect_nwbfile(nwbfile_path=str(path))
           if m.importance in (Importance.CRITICAL, Importance.ERROR,
                               Importance.PYNWB_VALIDATION)]
    assert bad == []
    # without any subject options too (the subject is then the recording's folder)
    code, _, err = run(["export", str(track), "--nwb", str(tmp_path / "plain.nwb")], capsys)
    assert code == 0, err
    assert [m for m in inspect_nwbfile(nwbfile_path=str(tmp_path / "plain.nwb"))
            if m.importance.value >= Importance.CRITICAL.value] == []
    poses = read_track(track)
    table_csv = np.genfromtxt(track / "pose.csv", delimiter=",", names=True, dtype=None,
                              encoding="utf-8")
    status = table_csv["status"]
    part_of = {"head": "body_status", "tail": "body_status", "left_hinge": "left_wing_status",
               "left_tip": "left_wing_status", "right_hinge": "right_wing_status",
               "right_tip": "right_wing_status"}
    kin = read_kinematics(track / "kinematics.csv")
    lm = FlyModel(poses.shape).landmarks(poses.state)
    with NWBHDF5IO(str(path), "r") as io:
        f = io.read()
        assert f.subject.subject_id == "f7" and f.subject.age == "P3D"
        b = f.processing["behavior"]
        pose = b["flytrack_pose"]
        assert pose.source_software == "flytrack"
        for name in LANDMARKS:
            s = pose.pose_estimation_series[name]
            assert s.unit == "meters" and s.rate == 6000.0
            assert np.allclose(s.data[:] * 1e3, lm[name], atol=1e-9)
            conf = s.confidence[:]
            part = table_csv[part_of[name]]  # the landmark's part's status
            assert np.all(conf[part == "ok"] == 1.0) and np.all(conf[part != "ok"] < 1.0)
            assert np.all(conf[status == "ok"] == 1.0)
        assert np.allclose(b["Position"]["body_position"].data[:] * 1e3, poses.state[:, :3])
        assert np.allclose(b["body_orientation"].data[:], poses.state[:, 3:7])
        assert np.allclose(b["left_stroke_position"].data[:], np.deg2rad(kin["left_stroke_deg"]),
                           equal_nan=True)
        assert b["right_angle_of_attack"].unit == "radians"
        table = b["frame_status"].to_dataframe()
        assert list(table["status"]) == list(status)
        for c in ("body_status", "left_wing_status", "right_wing_status"):
            assert list(table[c]) == list(table_csv[c])
        assert list(table["frame"]) == list(poses.frames)
        cams = [c for c in pose.pose_estimations.values()]
        assert len(cams) == 3
        dev = f.devices["cam1"]
        from flytrack.io import load_recording

        r = load_recording(rec)
        assert np.allclose(dev.intrinsic_matrix[:], r.cameras[0].K)
        assert np.allclose(dev.translation_vector[:] * 1e3, r.cameras[0].t)
        cam1 = pose.pose_estimations["cam1_projections"]
        video = cam1.source_video
        assert video.external_file[0].endswith("000000.png") and len(video.external_file) == 10
        assert np.allclose(cam1.pose_estimation_series["head"].data[:],
                           r.cameras[0].project(lm["head"]))


def test_export_errors_are_one_line(tracked, tmp_path, capsys):
    _, track = tracked
    (tmp_path / "empty").mkdir()
    code, _, err = run(["export", str(tmp_path / "empty"), "--nwb", str(tmp_path / "a.nwb")],
                       capsys)
    assert code == 2 and err.count("\n") == 1 and "no track here" in err
    (tmp_path / "b.nwb").write_text("mine")
    code, _, err = run(["export", str(track), "--nwb", str(tmp_path / "b.nwb")], capsys)
    assert code == 2 and "already exists" in err and "--overwrite" in err
    assert (tmp_path / "b.nwb").read_text() == "mine"
    code, _, err = run(["export", str(track), "--nwb", str(tmp_path / "c.h5")], capsys)
    assert code == 2 and "ending in .nwb" in err
    code, _, err = run(["export", str(track), "--nwb", str(tmp_path / "d.nwb"),
                        "--subject-id", "x", "--subject-age", "3 days"], capsys)
    assert code == 2 and "ISO 8601" in err
