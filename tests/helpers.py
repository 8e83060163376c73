"""Shared test helpers: small cameras, rotation comparison, test data, the command line."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flytrack.camera import Camera

DATA = Path(__file__).parent / "data"


def look_at_camera(center, target=(0.0, 0.0, 0.0), *, f=2000.0, size=(512, 480), name="cam",
                   roll=0.0) -> Camera:
    """A camera at ``center`` looking at ``target``, world z up in the image."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    down = np.array([0.0, 0.0, -1.0]) - (np.array([0.0, 0.0, -1.0]) @ z) * z
    if np.linalg.norm(down) < 1e-6:
        down = np.array([0.0, 1.0, 0.0]) - z[1] * z
    y = down / np.linalg.norm(down)
    x = np.cross(y, z)
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.stack([x, y, z])
    w, h = size
    K = np.array([[f, 0.0, (w - 1) / 2 + 3.0], [0.0, f * 1.01, (h - 1) / 2 - 2.0], [0, 0, 1.0]])
    return Camera(K, R, -R @ center, w, h, name)


def same_rotation(q1, q2, atol=1e-9) -> bool:
    """True when quaternions q1 and q2 (..., 4) are the same rotation (q ~ -q)."""
    d = np.abs(np.sum(np.asarray(q1) * np.asarray(q2), axis=-1))
    return bool(np.all(np.abs(d - 1.0) < atol))


def make_rig3():
    """Three near-orthogonal cameras 200 mm from the origin."""
    return [
        look_at_camera([0.0, -200.0, 10.0], name="cam1"),
        look_at_camera([200.0, 5.0, 0.0], name="cam2", roll=0.1),
        look_at_camera([3.0, 4.0, 200.0], name="cam3"),
    ]


def run_cli(args, capsys):
    """Exit code, stdout and stderr of the command line called with ``args``."""
    from flytrack.cli import main

    try:
        code = main(args)
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code or 0, out.out, out.err


def recording_in_format(rec_dir, name: str, write, suffix: str):
    """A second recording.toml (``name``) beside a synthetic recording whose cameras read
    their frames from one file each, written by ``write(frames (N, H, W), path)`` as
    ``<camera><suffix>``; returns its path."""
    import cv2

    text = (rec_dir / "recording.toml").read_text()
    for cam in ("cam1", "cam2", "cam3"):
        imgs = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                         for p in sorted((rec_dir / cam).glob("*.png"))])
        write(imgs, rec_dir / f"{cam}{suffix}")
        text = text.replace(f'frames = "{cam}/*.png"', f'frames = "{cam}{suffix}"')
    (rec_dir / name).write_text(text)
    return rec_dir / name


def model_fly_recording(tmp_path_factory, name: str, **kw):
    """A synthetic recording of the tracker's own model fly (no truth masks), made in a
    fresh temporary folder: for tests of the tracker's mechanics, not of its accuracy."""
    from flytrack.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp(name) / "rec"
    synthesize(out, SynthConfig(fly="model", masks=False, **kw))
    return out
