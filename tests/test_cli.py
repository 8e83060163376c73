"""The command line: one-line errors, exit code 2, nothing overwritten."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from helpers import run_cli as run


def test_synth_then_info(tmp_path, capsys):
    code, out, _ = run(["synth", str(tmp_path / "r"), "--frames", "3", "--size", "64",
                        "--fly-px", "24", "--no-masks"], capsys)
    assert code == 0 and "wrote 3 frames (voluntary, unlike fly, seed 0)" in out
    code, out, _ = run(["info", str(tmp_path / "r")], capsys)
    assert code == 0
    assert "3 frames at 6000 frames/s, 3 cameras" in out
    assert "init point head: reprojection error" in out


def test_existing_output_is_an_error_and_is_kept(tmp_path, capsys):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "x").write_text("mine")
    code, _, err = run(["synth", str(tmp_path / "r"), "--frames", "1"], capsys)
    assert code == 2
    assert err.count("\n") == 1 and "already exists" in err and "--overwrite" in err
    assert (tmp_path / "r" / "x").read_text() == "mine"


def test_bad_recording_is_one_line_exit_2(small_recording, capsys):
    (small_recording / "recording.toml").write_text("fps = 100\nframes_per_second = 3\n")
    code, _, err = run(["info", str(small_recording)], capsys)
    assert code == 2
    assert err.startswith("flytrack: error: ") and err.count("\n") == 1
    assert "unknown key 'frames_per_second'" in err


def test_bad_option_is_exit_2(capsys):
    code, _, err = run(["synth", "x", "--cameras", "7"], capsys)
    assert code == 2 and "--cameras" in err


def test_console_script_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "flytrack.cli", "info", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "no such recording file" in proc.stderr


def test_segment_writes_masks_table_and_figures(small_recording, tmp_path, capsys):
    out = tmp_path / "seg"
    code, stdout, err = run(["segment", str(small_recording), "-o", str(out), "--frames", "0:6"],
                            capsys)
    assert code == 0, err
    assert "segmented 6 frames x 3 cameras" in stdout
    import csv

    import h5py

    with h5py.File(out / "masks.h5") as f:
        assert f["cam1"].shape == (6, 128, 128)
        assert set(np.unique(f["cam2"][3])) <= {0, 1, 2} and (f["cam2"][3] == 2).any()
    with (out / "segmentation.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 18 and rows[0]["status"] in ("ok", "kept_threshold")
    assert (out / "overlay.png").stat().st_size > 1000
    assert (out / "histogram.png").stat().st_size > 1000
    # a second run keeps the outputs unless asked
    code, _, err = run(["segment", str(small_recording), "-o", str(out)], capsys)
    assert code == 2 and "already holds masks.h5" in err and err.count("\n") == 1
    code, _, err = run(["segment", str(small_recording), "-o", str(out), "--frames", "5:99"],
                       capsys)
    assert code == 2 and "--frames: expected 0 <= A < B <= 24" in err


def test_track_writes_pose_h5_and_kinematics(small_recording, tmp_path, capsys):
    out = tmp_path / "trk"
    code, stdout, err = run(["track", str(small_recording), "-o", str(out), "--frames", "0:6"],
                            capsys)
    assert code == 0, err
    assert "tracked 6 frames" in stdout
    import csv

    import h5py

    with (out / "pose.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and list(rows[0])[-5:] == [
        "residual_px", "status", "body_status", "left_wing_status", "right_wing_status"]
    for r in rows:
        assert r["status"] in ("ok", "poor_fit", "predicted", "lost")
        parts = [r[c] for c in ("body_status", "left_wing_status", "right_wing_status")]
        assert (r["status"] == "ok") == all(p == "ok" for p in parts)
    with h5py.File(out / "track.h5") as f:
        assert f["state"].shape == (6, 15) and f["covariance"].shape == (6, 15, 15)
        assert f["correspondences"].shape == (6, 3)
    with (out / "kinematics.csv").open() as fh:
        kin = list(csv.reader(fh))
    assert kin[0][5:8] == ["body_roll_deg", "body_pitch_deg", "body_yaw_deg"]
    assert kin[0][-1] == "quality" and len(kin) == 7
    assert [r[-1] for r in kin[1:]] == [
        "ok" if r["status"] == "ok" else r["status"] if r["status"] in ("predicted", "lost")
        else "+".join(p for p in ("body", "left_wing", "right_wing")
                      if r[f"{p}_status"] != "ok") for r in rows]
    code, _, err = run(["track", str(small_recording), "-o", str(out)], capsys)
    assert code == 2 and "already holds pose.csv" in err


def test_track_with_unusable_init_points_is_one_line_exit_2(small_recording, tmp_path, capsys):
    path = small_recording / "init_points.csv"
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("tail,cam1")
             and not ln.startswith("tail,cam2")]
    path.write_text("\n".join(lines) + "\n")
    code, _, err = run(["track", str(small_recording), "-o", str(tmp_path / "t")], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "point 'tail' is in 1 view; expected two or more" in err
    assert not (tmp_path / "t" / "pose.csv").exists()


def test_sheet_and_option_errors(small_recording, tmp_path, capsys):
    png = tmp_path / "sheet.png"
    code, out, err = run(["sheet", str(small_recording), "-o", str(png), "--frames", "0,5"],
                         capsys)
    assert code == 0 and png.stat().st_size > 1000
    code, _, err = run(["sheet", str(small_recording), "-o", str(png)], capsys)
    assert code == 2 and "already exists" in err
    code, _, err = run(["sheet", str(small_recording), "-o", str(tmp_path / "b.png"),
                        "--frames", "0,x"], capsys)
    assert code == 2 and "--frames: expected comma-separated whole numbers" in err
    code, _, err = run(["sheet", str(small_recording), "-o", str(tmp_path / "c.png"),
                        "--frames", "99"], capsys)
    assert code == 2 and "--frames: expected indices from 0 to 23" in err
    code, _, err = run(["segment", str(small_recording), "-o", str(tmp_path / "s"),
                        "--frames", "0:4", "--overlay-frame", "7"], capsys)
    assert code == 2 and "--overlay-frame: expected a frame in 0:4, got 7" in err
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, _, err = run(["track", str(small_recording), "-o", str(afile)], capsys)
    assert code == 2 and "expected a folder for the outputs, got a file" in err


def test_a_blank_frame_in_one_view_is_reported_with_its_camera_and_frame(small_recording,
                                                                         tmp_path, capsys):
    import json

    import cv2

    blank = small_recording / "cam2" / "000003.png"
    cv2.imwrite(str(blank), np.zeros(cv2.imread(str(blank), 0).shape, np.uint8))
    code, _, err = run(["track", str(small_recording), "-o", str(tmp_path / "t"), "--frames",
                        "0:6"], capsys)
    assert code == 0
    lines = [ln for ln in err.splitlines() if "unusable" in ln]
    assert len(lines) == 1 and "'cam2'" in lines[0] and "1 frame (3)" in lines[0]
    notes = json.loads((tmp_path / "t" / "summary.json").read_text())["unusable_views"]
    assert notes == [{"camera": "cam2", "frame": 3, "why": notes[0]["why"]}]
    assert "no foreground" in notes[0]["why"]


def test_overlay_draws_the_model_on_the_fly(small_recording, tmp_path, capsys):
    import av
    import cv2
    import h5py

    track = tmp_path / "t"
    code, _, err = run(["track", str(small_recording), "-o", str(track), "--frames", "0:6"],
                       capsys)
    assert code == 0, err
    code, _, err = run(["overlay", str(track), "--tile", "128"], capsys)
    assert code == 0, err
    with av.open(str(track / "overlay.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == 6  # one video frame per tracked frame
    code, _, err = run(["overlay", str(track), "--png", "-o", str(tmp_path / "png"),
                        "--tile", "128"], capsys)
    assert code == 0, err
    with h5py.File(small_recording / "truth_masks.h5") as f:
        for k in (0, 5):
            img = cv2.imread(str(tmp_path / "png" / f"{k:06d}.png")).astype(int)
            for c, name in enumerate(("cam1", "cam2", "cam3")):
                view = img[22:22 + 128, 128 * c:128 * (c + 1)]
                drawn = (np.abs(view[..., 0] - view[..., 2]) > 60)
                drawn[:20, :60] = False  # the camera's name
                near = cv2.dilate((f[name][k] > 0).astype(np.uint8), np.ones((5, 5))) > 0
                assert drawn.sum() > 30
                assert (drawn & near).sum() > 0.9 * drawn.sum()  # the outline lies on the fly
    code, _, err = run(["overlay", str(track)], capsys)
    assert code == 2 and "already exists" in err
    code, _, err = run(["overlay", str(tmp_path / "nothing")], capsys)
    assert code == 2 and err.count("\n") == 1 and "no track here" in err


def test_track_can_keep_the_wings_rotation_as_fitted(small_recording, tmp_path, capsys,
                                                     monkeypatch):
    """--keep-turned-over: the whole-track turn-over (wingflip.py) is not run, and
    track.h5 says which way the wings' rotation was left."""
    import json

    import h5py

    import flytrack.track as T

    calls = []
    real = T.flip_result
    monkeypatch.setattr(T, "flip_result", lambda r, cfg: calls.append(cfg.enabled) or real(r, cfg))
    for flag, said in (([], "leading edge leads"), (["--keep-turned-over"], "as fitted")):
        out = tmp_path / said.replace(" ", "_")
        code, _, err = run(["track", str(small_recording), "-o", str(out), "--frames", "0:6",
                            *flag], capsys)
        assert code == 0, err
        with h5py.File(out / "track.h5") as f:
            assert json.loads(f.attrs["options"])["wing_rotation"] == said
            assert json.loads(f.attrs["turned_over"]) == {} or not flag
    # once for the backward pass's wings, once for the whole track; neither with the flag
    assert calls == [True, True, False, False]


def test_track_can_keep_the_models_wing_outline(small_recording, tmp_path, capsys,
                                                monkeypatch):
    """--fixed-wings: the wings' chord profile is not fitted, and track.h5 says so."""
    import json

    import h5py

    import flytrack.track as T

    seen = []
    real = T.track_recording

    def spy(rec, **kw):
        seen.append(kw["config"].fit_wings)
        return real(rec, **kw)

    monkeypatch.setattr(T, "track_recording", spy)
    for flag, said in (([], "chord profile fitted"), (["--fixed-wings"], "the model's")):
        out = tmp_path / str(len(seen))
        code, _, err = run(["track", str(small_recording), "-o", str(out), "--frames", "0:6",
                            *flag], capsys)
        assert code == 0, err
        with h5py.File(out / "track.h5") as f:
            assert json.loads(f.attrs["options"])["wing_outline"] == said
    assert seen[0] is True and seen[-1] is False


def test_track_can_go_forward_only(small_recording, tmp_path, capsys, monkeypatch):
    """--one-way: the recording is not tracked backwards as well, and track.h5 says so."""
    import json

    import h5py

    import flytrack.track as T

    seen = []
    real = T._wings_both_ways

    def spy(rec, result, *a, **kw):
        seen.append(result.n)
        return real(rec, result, *a, **kw)

    monkeypatch.setattr(T, "_wings_both_ways", spy)
    for flag, said in (([], "better of forward and backward"), (["--one-way"], "forward only")):
        out = tmp_path / flag[0].strip("-") if flag else tmp_path / "both"
        code, _, err = run(["track", str(small_recording), "-o", str(out), "--frames", "0:6",
                            *flag], capsys)
        assert code == 0, err
        with h5py.File(out / "track.h5") as f:
            assert json.loads(f.attrs["options"])["wings"] == said
    assert seen == [6]  # once, for the run without the flag


def test_track_can_predict_from_the_database_alone(small_recording, tmp_path, capsys,
                                                   monkeypatch):
    """--database-only: the track's own wingbeats are never asked, and track.h5 says so."""
    import flytrack.prior as P

    asked = []
    real = P.OwnWingbeats.predict

    def spy(self, history):
        asked.append(len(history))
        return real(self, history)

    monkeypatch.setattr(P.OwnWingbeats, "predict", spy)
    said = {}
    for flag in ([], ["--database-only"], ["--no-prior"]):
        before = len(asked)
        attrs = _tracked_attrs(small_recording, tmp_path / (flag[0].strip("-") if flag else "own"),
                               ["--frames", "0:5", "--one-way", *flag], capsys)
        said[tuple(flag)] = (attrs["options"]["prediction"], len(asked) - before)
    assert said[()][0].startswith("the track's own wingbeats") and said[()][1] > 0
    assert said[("--database-only",)] == ("the database", 0)
    assert said[("--no-prior",)] == ("constant velocity", 0)


def _tracked_attrs(recording, out, args, capsys) -> dict:
    """``flytrack track RECORDING -o OUT ARGS`` (which must succeed) and its track.h5's
    attributes, the JSON ones decoded."""
    import json

    import h5py

    code, _, err = run(["track", str(recording), "-o", str(out), *args], capsys)
    assert code == 0, err
    with h5py.File(out / "track.h5") as f:
        return {k: json.loads(v) if k in ("options", "shape", "span_searched") else v
                for k, v in f.attrs.items()}


def test_track_measures_the_body_about_the_clicked_axis_unless_asked(small_recording, tmp_path,
                                                                     capsys):
    """By default the body frame is turned to the clicks' head-tail line (track.h5's shape
    says by how much); --model-axis keeps the model's own axis."""
    turns = {}
    for flag in ([], ["--model-axis"]):
        attrs = _tracked_attrs(small_recording, tmp_path / ("model" if flag else "clicked"),
                               ["--frames", "0:4", "--one-way", *flag], capsys)
        said = attrs["options"]["body_axis"]
        turns[bool(flag)] = attrs["shape"]["axis_pitch_deg"]
        assert said.startswith("the model's" if flag else "the clicked head-tail line")
    assert turns[True] == 0.0 and 0.0 < abs(turns[False]) < 15.0


def test_track_searches_the_wings_about_their_span_unless_asked(small_recording, tmp_path,
                                                                capsys, monkeypatch):
    """By default each badly fitting wing's rotation about its span is searched again once
    the track is done (track.h5 lists the frames it changed); --no-span-search skips it."""
    import flytrack.track as T
    from flytrack.cli import SPAN_SEARCH_SAID

    seen = []
    real = T.search_span_rotations

    def spy(rec, result, *a, **kw):
        seen.append(kw["cfg"].enabled)
        return real(rec, result, *a, **kw)

    monkeypatch.setattr(T, "search_span_rotations", spy)
    for flag in ([], ["--no-span-search"]):
        attrs = _tracked_attrs(small_recording, tmp_path / ("off" if flag else "on"),
                               ["--frames", "0:5", "--one-way", *flag], capsys)
        said, changed = attrs["options"]["span_search"], attrs["span_searched"]
        assert said == ("off" if flag else SPAN_SEARCH_SAID)
        assert set(changed) == {"left_wing", "right_wing"}
        assert all(0 <= k < 5 for v in changed.values() for k in v)
        if flag:
            assert changed == {"left_wing": [], "right_wing": []}
    assert seen == [True, False]  # searched for the run without the flag only
