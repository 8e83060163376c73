"""Camera file formats (Photron MRAW, video) and calibration imports, on real and made files."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest

from flytrack.calibration import (
    read_any_calibration,
    read_multicamselfcal,
    write_any_calibration,
)
from flytrack.camera import camera_from_projection, point_ray_distance
from flytrack.errors import CalibrationError, RecordingError
from flytrack.io import load_recording, open_frames
from flytrack.sources import MrawFile, VideoFile

from helpers import DATA, make_rig3, recording_in_format, run_cli

PHOTRON = DATA / "photron"
MCSC = DATA / "flydra_sample_calibration"


@pytest.mark.parametrize("name,shape", [("beam", (4, 80, 1024)), ("ball_12bit", (15, 384, 384))])
def test_photron_files_read_like_pymraw(name, shape):
    import pyMRAW

    ref, cih = pyMRAW.load_video(str(PHOTRON / f"{name}.cihx"))
    src = open_frames(f"{name}.cihx", PHOTRON, context="test")
    assert isinstance(src, MrawFile)
    assert (len(src),) + src.shape == shape and src.dtype == np.uint16
    assert src.max_value == 4095.0  # 12 effective bits, normalised once
    frames = np.stack([src[k] for k in range(len(src))])
    assert np.array_equal(frames, np.asarray(ref))
    assert src.read_float(len(src) - 1).max() <= 1.0
    assert np.array_equal(MrawFile(PHOTRON / f"{name}.mraw")[1], ref[1])  # either file opens


def test_truncated_or_lonely_mraw_is_refused(tmp_path):
    shutil.copy(PHOTRON / "beam.cihx", tmp_path / "beam.cihx")
    (tmp_path / "beam.mraw").write_bytes((PHOTRON / "beam.mraw").read_bytes()[:1000])
    with pytest.raises(RecordingError, match="truncated"):
        MrawFile(tmp_path / "beam.mraw")
    (tmp_path / "solo.mraw").write_bytes(b"\0" * 10)
    with pytest.raises(RecordingError, match="no .cihx or .cih header"):
        MrawFile(tmp_path / "solo.mraw")


def _write_video(path, frames, codec, pix_fmt):
    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=250)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], pix_fmt
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="gray")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def test_video_random_access_is_exact_and_lossy_codecs_are_warned(tmp_path):
    rng = np.random.default_rng(81)
    frames = rng.integers(0, 256, (24, 48, 64), dtype=np.uint8)
    _write_video(tmp_path / "v.mkv", frames, "ffv1", "gray")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        v = VideoFile(tmp_path / "v.mkv")
    assert len(v) == 24 and v.shape == (48, 64) and v.dtype == np.uint8
    for k in (7, 0, 23, 22, 3, 4, 5, 16):
        assert np.array_equal(v[k], frames[k])
    with pytest.raises(RecordingError, match="expected 30 frames"):
        VideoFile(tmp_path / "v.mkv", expected_frames=30)
    _write_video(tmp_path / "v.mp4", frames, "mpeg4", "yuv420p")
    with pytest.warns(UserWarning, match="lossy"):
        VideoFile(tmp_path / "v.mp4")
    (tmp_path / "bad.avi").write_bytes(b"not a video")
    with pytest.raises(RecordingError, match="cannot open as a video"):
        VideoFile(tmp_path / "bad.avi")


def test_an_mraw_recording_tracks_like_its_png_version(tmp_path):
    import pyMRAW

    from flytrack.synth import SynthConfig, synthesize
    from flytrack.track import track_recording

    rec_dir = synthesize(tmp_path / "rec", SynthConfig(frames=6, size=256, fly_px=70.0, seed=82,
                                                       masks=False))
    toml = recording_in_format(
        rec_dir, "mraw.toml", lambda imgs, p: pyMRAW.save_mraw(imgs, str(p), bit_depth=8), ".cih")
    png, mraw = load_recording(rec_dir), load_recording(toml)
    assert isinstance(mraw.frames[0], MrawFile)
    a = track_recording(png, frames=range(0, 4), prior=None)
    b = track_recording(mraw, frames=range(0, 4), prior=None)
    assert np.array_equal(a.state, b.state)


def _points(n=40, seed=83):
    return np.random.default_rng(seed).uniform(-5, 5, (n, 3))


def test_dlt_to_anipose_to_dlt_reprojects_within_1e6_px(tmp_path):
    cams = make_rig3()
    write_any_calibration(tmp_path / "c.csv", cams, "dlt", pixel_origin="bottom-left")
    sizes = [(c.width, c.height) for c in cams]
    a = read_any_calibration(tmp_path / "c.csv", sizes=sizes, pixel_origin="bottom-left")
    write_any_calibration(tmp_path / "c.toml", a, "anipose")
    b = read_any_calibration(tmp_path / "c.toml")
    write_any_calibration(tmp_path / "d.csv", b, "dlt")
    c = read_any_calibration(tmp_path / "d.csv", sizes=sizes)
    X = _points()
    for c0, c3 in zip(cams, c, strict=True):
        assert np.abs(c0.project(X) - c3.project(X)).max() < 1e-6
    # flytrack's own TOML keeps distortion; a DLT file refuses it
    m = read_multicamselfcal(MCSC)
    write_any_calibration(tmp_path / "m.toml", m, "flytrack")
    m2 = read_any_calibration(tmp_path / "m.toml")
    assert np.abs(m[0].project(X + [990, 180, 1170]) - m2[0].project(X + [990, 180, 1170])
                  ).max() < 1e-9
    with pytest.raises(CalibrationError, match="no lens distortion"):
        write_any_calibration(tmp_path / "m.csv", m, "dlt")


def test_multicamselfcal_sample_reprojects_no_worse_than_its_P():
    cams = read_any_calibration(MCSC)
    assert [c.name for c in cams] == ["cam1", "cam2", "cam3"] and cams[0].width == 656
    for i, cam in enumerate(cams, start=1):
        pts = np.loadtxt(MCSC / f"cam{i}.points4cal.dat")
        X, uv = pts[:, :3], pts[:, 4:6]
        plain = camera_from_projection(np.loadtxt(MCSC / f"camera{i}.Pmat.cal"), 656, 491)
        e_p = np.linalg.norm(plain.project(X) - uv, axis=1).mean()
        e_d = np.linalg.norm(cam.project(X) - uv, axis=1).mean()
        assert e_d <= e_p and e_d < 0.3
        # rays of the recorded (distorted) pixels pass near the points
        n, m = cam.rays(uv)
        assert np.median(point_ray_distance(X, n, m)) < 0.3


def test_distortion_round_trip_and_bad_coefficients():
    cam = read_multicamselfcal(MCSC)[0]
    rng = np.random.default_rng(84)
    ideal = rng.uniform([0, 0], [656, 491], (200, 2))
    assert np.abs(cam.undistort(cam.distort(ideal)) - ideal).max() < 1e-6
    from dataclasses import replace

    with pytest.raises(CalibrationError, match="distortion"):
        replace(cam, dist=(0.1, 0.2, 0.3))


def test_calib_cli_convert_and_check(tmp_path, capsys):
    from flytrack.synth import SynthConfig, synthesize

    def run(args):
        return run_cli(args, capsys)

    rec = synthesize(tmp_path / "rec", SynthConfig(frames=2, size=128, fly_px=40.0, seed=85,
                                                   masks=False))
    code, out, err = run(["calib", "check", str(rec)])
    assert code == 0, err
    rows = [ln.split() for ln in out.splitlines() if ln.startswith("cam") and "px" not in ln]
    assert len(rows) == 3 and all(float(r[2]) < 3.0 for r in rows)
    assert (rec / "rig.png").stat().st_size > 5000
    code, out, err = run(["calib", "convert", str(MCSC), str(tmp_path / "m.toml")])
    assert code == 0 and "multicamselfcal" in out
    code, out, err = run(["calib", "convert", str(MCSC), str(tmp_path / "m.toml")])
    assert code == 2 and "already exists" in err
    code, out, err = run(["calib", "convert", str(rec / "calibration.csv"),
                          str(tmp_path / "x.toml"), "--sizes", "128x128"])
    assert code == 2 and "image size for each of its 3 cameras" in err and err.count("\n") == 1


def test_a_video_recording_tracks_the_same_read_ahead_or_in_turn(tmp_path):
    """Lossless video, no background given: the tracker's process decodes frames (to
    estimate the background) before reading ahead starts; a video is then read ahead in
    threads (a decoder does not survive a fork), to the same poses."""
    import re

    import cv2

    from flytrack.synth import SynthConfig, synthesize
    from flytrack.track import TrackConfig, track_recording

    rec_dir = synthesize(tmp_path / "rec", SynthConfig(frames=8, size=256, fly_px=70.0, seed=84,
                                                       masks=False))
    text = (rec_dir / "recording.toml").read_text()
    text = re.sub(r"(?m)^background.*\n", "", text)
    for name in ("cam1", "cam2", "cam3"):
        imgs = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                         for p in sorted((rec_dir / name).glob("*.png"))])
        _write_video(rec_dir / f"{name}.mkv", imgs, "ffv1", "gray")
        text = text.replace(f'frames = "{name}/*.png"', f'frames = "{name}.mkv"')
    (rec_dir / "video.toml").write_text(text)
    rec = load_recording(rec_dir / "video.toml")
    assert isinstance(rec.frames[0], VideoFile) and rec.background(0) is None
    a = track_recording(rec, frames=range(0, 6), prior=None, config=TrackConfig(read_workers=0))
    b = track_recording(load_recording(rec_dir / "video.toml"), frames=range(0, 6), prior=None,
                        config=TrackConfig(read_workers=1, segment_process=True))
    assert np.array_equal(a.state, b.state) and b.n == 6
