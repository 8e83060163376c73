"""Phantom .cine files: real files of two header versions, packed frames, refusals, and a
recording of cine files that tracks like its PNG version."""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pytest

from flytrack.cine import CineFile
from flytrack.errors import RecordingError
from flytrack.io import load_recording

from helpers import DATA, recording_in_format
from helpers import run_cli as run

PHANTOM = DATA / "phantom"


def _raw_frame(path, k):
    """Frame k read straight from the bytes (independent of the reader): the header's
    image-offset table, the annotation's size, 16-bit pixels, rows bottom-up."""
    b = path.read_bytes()
    count, off_offsets = struct.unpack_from("<I", b, 20)[0], struct.unpack_from("<I", b, 32)[0]
    width, height = struct.unpack_from("<ii", b, 48)
    start = struct.unpack_from("<Q", b, off_offsets + 8 * k)[0]
    ann = struct.unpack_from("<I", b, start)[0]
    px = np.frombuffer(b, "<u2", count=width * height, offset=start + ann)
    return px.reshape(height, width)[::-1], count


@pytest.mark.parametrize(("name", "n", "shape", "bits", "fps", "first"), [
    ("cine_781", 15, (256, 256), 12, 90000.0, -5417),
    ("cine_legacy", 97, (128, 128), 14, 35087.0, -7722),
])
def test_real_cine_files(name, n, shape, bits, fps, first):
    c = CineFile(PHANTOM / f"{name}.cine")
    assert len(c) == n and c.shape == shape and c.dtype == np.uint16
    assert c.effective_bits == bits and c.max_value == 2**bits - 1
    assert c.fps == fps and c.first_image_no == first
    assert c.trigger_frames[0] == first and c.trigger_frames[-1] == first + n - 1
    for k in (0, n // 2, n - 1):
        ref, count = _raw_frame(PHANTOM / f"{name}.cine", k)
        assert count == n and np.array_equal(c[k], ref)
    assert c[-1].max() <= c.max_value


def test_pinned_pixels_of_the_real_files():
    c = CineFile(PHANTOM / "cine_781.cine")
    assert c[0][0, :5].tolist() == [2921, 2921, 2949, 2942, 2970]
    assert c[0][-1, :5].tolist() == [2864, 2900, 2885, 2878, 2864]
    assert (int(c[0].min()), int(c[0].max())) == (75, 3028)
    legacy = CineFile(PHANTOM / "cine_legacy.cine")
    assert int(legacy[0].max()) == 6081


def _pack12(px):
    p = px.reshape(-1, 2).astype(np.uint32)
    out = np.empty((len(p), 3), np.uint8)
    out[:, 0] = p[:, 0] >> 4
    out[:, 1] = ((p[:, 0] & 0xF) << 4) | (p[:, 1] >> 8)
    out[:, 2] = p[:, 1] & 0xFF
    return out.ravel()


def _pack10(px):
    p = px.reshape(-1, 4).astype(np.uint64)
    word = (p[:, 0] << 30) | (p[:, 1] << 20) | (p[:, 2] << 10) | p[:, 3]  # 40 bits, MSB first
    return np.stack([(word >> s) & 0xFF for s in (32, 24, 16, 8, 0)], 1).astype(np.uint8).ravel()


def write_cine(path, frames, *, bits, real_bpp, fps=6000.0, first=-10, version=1, cfa=0):
    """A minimal cine file of the published layout (test helper, independent of the reader)."""
    n, h, w = frames.shape
    if bits == 8:
        data = [f[::-1].astype(np.uint8).tobytes() for f in frames]
    elif bits == 16:
        data = [f[::-1].astype("<u2").tobytes() for f in frames]
    else:
        data = [(_pack12 if bits == 12 else _pack10)(f).tobytes() for f in frames]
    size = len(data[0])
    setup = bytearray(1024)
    struct.pack_into("<H", setup, 0, int(fps) if fps < 65535 else 65535)
    setup[140:142] = b"ST"
    struct.pack_into("<H", setup, 142, len(setup))
    struct.pack_into("<I", setup, 768, int(fps))
    struct.pack_into("<I", setup, 808, cfa)
    struct.pack_into("<I", setup, 896, real_bpp)
    off_setup = 44 + 40
    off_offsets = off_setup + len(setup)
    first_image = off_offsets + 8 * n
    offsets = [first_image + k * (8 + size) for k in range(n)]
    head = struct.pack("<2sHHHiIiIIIIQ", b"CI", 44, 0, version, first, n, first, n, 44,
                       off_setup, off_offsets, 0)
    bitmap = struct.pack("<IiiHHIIiiII", 40, w, h, 1, 8 if bits == 8 else 16, 0, size, 0, 0,
                         0, 2**real_bpp)
    body = b"".join(struct.pack("<II", 8, size) + d for d in data)
    path.write_bytes(head + bitmap + bytes(setup) + struct.pack(f"<{n}Q", *offsets) + body)


@pytest.mark.parametrize("bits", [8, 10, 12, 16])
def test_packed_and_plain_frames_round_trip(tmp_path, bits):
    rng = np.random.default_rng(bits)
    top = 2**min(bits, 12) - 1
    frames = rng.integers(0, top + 1, (3, 6, 8)).astype(np.uint16)
    write_cine(tmp_path / "a.cine", frames, bits=bits, real_bpp=min(bits, 12))
    c = CineFile(tmp_path / "a.cine")
    assert len(c) == 3 and c.shape == (6, 8) and c.bits == bits
    assert c.effective_bits == min(bits, 12) and c.fps == 6000.0
    for k in range(3):
        assert np.array_equal(c[k], frames[k])


def test_bad_cine_files_are_refused(tmp_path):
    src = (PHANTOM / "cine_781.cine").read_bytes()
    (tmp_path / "cut.cine").write_bytes(src[: len(src) // 2])
    with pytest.raises(RecordingError, match="truncated"):
        CineFile(tmp_path / "cut.cine")
    bad = bytearray(src)
    struct.pack_into("<H", bad, 6, 7)  # header version 7
    (tmp_path / "v7.cine").write_bytes(bytes(bad))
    with pytest.raises(RecordingError, match="unknown cine header version 7"):
        CineFile(tmp_path / "v7.cine")
    frames = np.zeros((2, 4, 4), np.uint16)
    write_cine(tmp_path / "colour.cine", frames, bits=16, real_bpp=12, cfa=3)
    with pytest.raises(RecordingError, match="colour cine file"):
        CineFile(tmp_path / "colour.cine")
    (tmp_path / "x.cine").write_bytes(b"PK" + b"\0" * 100)
    with pytest.raises(RecordingError, match="not a Phantom cine file"):
        CineFile(tmp_path / "x.cine")


def _cine_recording(tmp_path, cine_name="cine_781.cine"):
    """A recording of three views, each the real cine file, in a made rig of its size."""
    from flytrack.calibration import write_any_calibration
    from flytrack.synth import make_rig

    rec = tmp_path / "rec"
    rec.mkdir()
    cams = make_rig(np.random.default_rng(1), 3, 256)
    write_any_calibration(rec / "cal.csv", cams, "dlt")
    lines = ["fps = 90000.0", 'calibration = "cal.csv"', ""]
    for c in cams:
        shutil.copy(PHANTOM / cine_name, rec / f"{c.name}.cine")
        lines += ["[[cameras]]", f'name = "{c.name}"', f'frames = "{c.name}.cine"', ""]
    (rec / "recording.toml").write_text("\n".join(lines))
    return rec


def test_a_recording_of_real_cine_files_passes_info(tmp_path, capsys):
    rec = _cine_recording(tmp_path)
    code, out, err = run(["info", str(rec)], capsys)
    assert code == 0, err
    assert "15 frames at 90000 frames/s, 3 cameras" in out
    assert "12 effective bits, recorded at 90000 frames/s, frames -5417..-5403 from the trigger" \
        in out
    code, out, err = run(["segment", str(rec), "-o", str(tmp_path / "seg"), "--frames", "0:3",
                          "--estimate-background"], capsys)
    assert code == 0, err


def test_a_truncated_cine_in_a_recording_is_one_line(tmp_path, capsys):
    rec = _cine_recording(tmp_path)
    data = (rec / "cam2.cine").read_bytes()
    (rec / "cam2.cine").write_bytes(data[:-1000])
    code, _, err = run(["info", str(rec)], capsys)
    assert code == 2 and err.count("\n") == 1 and "cam2.cine" in err and "truncated" in err


def test_a_cine_recording_tracks_like_its_png_version(tmp_path):
    from flytrack.synth import SynthConfig, synthesize
    from flytrack.track import track_recording

    rec_dir = synthesize(tmp_path / "rec", SynthConfig(frames=5, size=192, fly_px=60.0, seed=86,
                                                       masks=False, fly="model"))
    toml = recording_in_format(rec_dir, "cine.toml",
                               lambda imgs, p: write_cine(p, imgs, bits=8, real_bpp=8), ".cine")
    png, cine = load_recording(rec_dir), load_recording(toml)
    assert isinstance(cine.frames[0], CineFile)
    a = track_recording(png, frames=range(0, 3), prior=None)
    b = track_recording(cine, frames=range(0, 3), prior=None)
    assert np.array_equal(a.state, b.state) and a.status == b.status
