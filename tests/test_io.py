"""Loading recordings: every kind of bad input is a one-line error naming the file."""

from __future__ import annotations

import numpy as np
import pytest

from flytrack.errors import CalibrationError, RecordingError
from flytrack.io import atomic_path, load_recording, read_init_points


def _edit_toml(rec, old, new):
    path = rec / "recording.toml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_loads_a_recording_lazily(small_recording):
    rec = load_recording(small_recording / "recording.toml")
    assert rec.camera_names == ["cam1", "cam2", "cam3"]
    f = rec.frame(2, 5)
    assert f.dtype == np.float32 and f.shape == (128, 128) and 0.0 <= f.min() <= f.max() <= 1.0
    assert rec.background(0).shape == (128, 128)
    assert set(rec.init_points) == {"head", "tail", "left_hinge", "left_tip", "right_hinge",
                                    "right_tip"}
    assert rec.init_points["head"].shape == (3, 2)


def test_unknown_key(small_recording):
    _edit_toml(small_recording, "fps =", "fsp = 1\nfps =")
    with pytest.raises(RecordingError, match=r"recording.toml: unknown key 'fsp'"):
        load_recording(small_recording)


def test_unknown_camera_key(small_recording):
    _edit_toml(small_recording, 'name = "cam2"', 'name = "cam2"\nexposure = 3')
    with pytest.raises(RecordingError, match=r"camera 2: unknown key 'exposure'"):
        load_recording(small_recording)


def test_missing_frames_folder(small_recording):
    _edit_toml(small_recording, 'frames = "cam3/*.png"', 'frames = "cam9/*.png"')
    with pytest.raises(RecordingError, match=r"camera 'cam3': frames 'cam9/\*.png': folder does "
                                             r"not exist"):
        load_recording(small_recording)


def test_camera_count_differs_from_calibration(small_recording):
    text = (small_recording / "recording.toml").read_text()
    cut = text.index('[[cameras]]\nname = "cam3"')
    (small_recording / "recording.toml").write_text(text[:cut])
    with pytest.raises(RecordingError, match="calibration.csv has 3 cameras but "
                                             "recording.toml lists 2"):
        load_recording(small_recording)


def test_cameras_with_different_frame_counts(small_recording):
    (small_recording / "cam2" / "000023.png").unlink()
    with pytest.raises(RecordingError, match=r"same number of frames in every camera, got "
                                             r"cam1: 24, cam2: 23, cam3: 24"):
        load_recording(small_recording)


def test_colour_frame(small_recording):
    import cv2

    img = np.zeros((128, 128, 3), np.uint8)
    img[..., 2] = 200
    cv2.imwrite(str(small_recording / "cam1" / "000000.png"), img)
    with pytest.raises(RecordingError, match=r"000000.png: expected a grayscale frame, got a "
                                             r"colour image"):
        load_recording(small_recording)


def test_unreadable_frame_at_load_and_later(small_recording):
    (small_recording / "cam1" / "000007.png").write_bytes(b"not a png")
    rec = load_recording(small_recording)  # the first frame is fine
    with pytest.raises(RecordingError, match=r"000007.png: cannot read image"):
        rec.frame(0, 7)
    (small_recording / "cam1" / "000000.png").write_bytes(b"")
    with pytest.raises(RecordingError, match=r"000000.png: cannot read image"):
        load_recording(small_recording)


def test_frame_of_another_size(small_recording):
    import cv2

    cv2.imwrite(str(small_recording / "cam3" / "000004.png"), np.zeros((64, 64), np.uint8))
    rec = load_recording(small_recording)
    with pytest.raises(RecordingError, match=r"000004.png: expected a 128x128 uint8 frame"):
        rec.frame(2, 4)


@pytest.mark.parametrize(
    ("text", "msg"),
    [("1,2,3\n" * 10, "expected 11 rows"), ("a,b,c\n" * 11, "expected numbers in DLT row 1")],
)
def test_bad_dlt_file_in_a_recording(small_recording, text, msg):
    (small_recording / "calibration.csv").write_text(text)
    with pytest.raises(CalibrationError, match=msg) as info:
        load_recording(small_recording)
    assert "calibration.csv" in str(info.value)


def test_missing_recording_and_bad_values(small_recording, tmp_path):
    with pytest.raises(RecordingError, match="no such recording file"):
        load_recording(tmp_path / "nothing")
    _edit_toml(small_recording, "fps = 6000.0", "fps = -1")
    with pytest.raises(RecordingError, match="expected 'fps' a positive number, got -1"):
        load_recording(small_recording)


def test_background_of_the_wrong_size(small_recording):
    import cv2

    cv2.imwrite(str(small_recording / "cam1_background.png"), np.zeros((50, 60), np.uint8))
    rec = load_recording(small_recording)
    with pytest.raises(RecordingError, match=r"cam1_background.png: expected a background of "
                                             r"the frames' size 128x128, got 60x50"):
        rec.background(0)


def test_init_points_errors(tmp_path):
    p = tmp_path / "init.csv"
    p.write_text("point,camera,u,v\nhed,cam1,1,2\n")
    with pytest.raises(RecordingError, match="line 2: unknown point 'hed'"):
        read_init_points(p, ["cam1"])
    p.write_text("point,camera,u,v\nhead,cam7,1,2\n")
    with pytest.raises(RecordingError, match="unknown camera 'cam7'"):
        read_init_points(p, ["cam1"])
    p.write_text("pt,cam,x,y\n")
    with pytest.raises(RecordingError, match="expected header 'point,camera,u,v'"):
        read_init_points(p, ["cam1"])
    p.write_text("point,camera,u,v\nhead,cam1,1,2\ntail,cam1,4,5\n")
    pts = read_init_points(p, ["cam1", "cam2"], heights=[100, 100], pixel_origin="bottom-left")
    assert np.allclose(pts["head"][0], [0.0, 98.0]) and np.all(np.isnan(pts["head"][1]))


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]
    with atomic_path(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"


def test_dltdv_xypts_init_points_bottom_left_and_nan(tmp_path):
    from flytrack.io import load_recording
    from flytrack.model import LANDMARKS
    from flytrack.synth import SynthConfig, synthesize

    rec_dir = synthesize(tmp_path / "rec", SynthConfig(frames=2, size=160, fly_px=50.0,
                                                       seed=61, masks=False))
    rec = load_recording(rec_dir)
    H = [c.height for c in rec.cameras]
    # as DLTdv writes it: one row a frame, pt{i}_cam{j}_X/Y, y up from the bottom-left
    # corner, 1-based, NaN where a point was not clicked
    header, row = [], []
    for i, name in enumerate(LANDMARKS):
        for j in range(3):
            u, v = rec.init_points[name][j]
            if name == "left_tip" and j == 2:
                u = v = np.nan
            header += [f"pt{i + 1}_cam{j + 1}_X", f"pt{i + 1}_cam{j + 1}_Y"]
            row += [u + 1.0, H[j] - v]
    cells = ["NaN" if not np.isfinite(x) else str(float(x)) for x in row]
    lines = [",".join(header), ",".join(cells), ",".join(["NaN"] * len(header))]
    (rec_dir / "clicks_xypts.csv").write_text("\n".join(lines) + "\n")
    toml = rec_dir / "recording.toml"
    toml.write_text(toml.read_text().replace('"init_points.csv"', '"clicks_xypts.csv"'))
    rec2 = load_recording(rec_dir)
    for name in LANDMARKS:
        a, b = rec.init_points[name], rec2.init_points[name]
        if name == "left_tip":
            assert np.all(np.isnan(b[2])) and np.allclose(a[:2], b[:2])
        else:
            assert np.allclose(a, b, atol=1e-9)
    # wrong point names, and a row with nothing clicked, are clear errors
    (rec_dir / "clicks_xypts.csv").write_text(
        "\n".join([",".join(h.lower() for h in header), lines[1]]) + "\n")
    with pytest.raises(RecordingError, match="missing column 'pt1_cam1_X'"):
        load_recording(rec_dir)
    (rec_dir / "clicks_xypts.csv").write_text("\n".join([lines[0], lines[2]]) + "\n")
    with pytest.raises(RecordingError, match="no clicked point"):
        load_recording(rec_dir)
