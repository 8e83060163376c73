"""Recordings on disk: ``recording.toml``, frames per camera, backgrounds, init points.

The format is DESIGN.md's. Loading validates everything that can be checked without
reading every frame (keys, files, camera and frame counts, the first frame of each camera);
frames are then read lazily, by index. Writing helpers never leave a partial file: they
write to a temporary name beside the target and rename it.
"""

from __future__ import annotations

import contextlib
import csv
import glob
import os
import re
import shutil
import tempfile
import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .camera import (
    Camera,
    pixel_origin_matrix,
    read_calibration,
    read_dlt_csv,
)
from .errors import OutputExistsError, RecordingError
from .model import LANDMARKS

__all__ = [
    "POSE_COLUMNS",
    "FrameSource",
    "ImageSequence",
    "MultiPageTiff",
    "Recording",
    "atomic_path",
    "check_outputs",
    "load_recording",
    "open_frames",
    "prepare_output_dir",
    "read_image",
    "read_init_points",
    "read_xypts",
    "write_table",
]

#: the state columns of pose.csv and truth.csv (DESIGN.md)
POSE_COLUMNS = (
    "frame", "time_s", "x", "y", "z", "qb_x", "qb_y", "qb_z", "qb_w",
    "qlw_x", "qlw_y", "qlw_z", "qlw_w", "qrw_x", "qrw_y", "qrw_z", "qrw_w",
)

IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm"}
TIFF_SUFFIXES = {".tif", ".tiff"}


# -- atomic output -----------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_path(path: str | Path, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block ends.

    On an exception the temporary file or folder is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if directory:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        os.chmod(tmp, 0o777 & ~_umask())
    else:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix,
                                    dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results are for sharing
    try:
        yield tmp
        if directory and path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise


def check_outputs(out: str | Path, names, *, overwrite: bool) -> None:
    """Refuse to replace existing result files in folder ``out`` unless asked: one error
    naming them all."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out}: expected a folder for the outputs, got a file")
    existing = [n for n in names if (out / n).exists()]
    if existing and not overwrite:
        raise OutputExistsError(
            f"{out}: already holds {', '.join(existing)}; pass --overwrite to replace"
        )


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def prepare_output_dir(path: str | Path, *, overwrite: bool) -> Path:
    """Check that an output folder may be written: absent, or ``overwrite`` given."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(
            f"{path}: already exists; expected a new output path (pass --overwrite to replace it)"
        )
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path}: expected a folder for the output, got a file")
    return path


# -- frames ------------------------------------------------------------------------------------
def read_image(path: str | Path) -> np.ndarray:
    """Read one grayscale 8- or 16-bit image, native dtype, (H, W)."""
    path = Path(path)
    if path.suffix.lower() in TIFF_SUFFIXES:
        import tifffile

        try:
            img = tifffile.imread(path)
        except Exception as exc:  # tifffile raises many types for a broken file
            raise RecordingError(f"{path}: cannot read image ({exc})") from None
    else:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RecordingError(f"{path}: cannot read image (missing, empty or not an image)")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        chans = img[..., :3]
        if np.all(chans == chans[..., :1]):
            img = np.ascontiguousarray(img[..., 0])
        else:
            raise RecordingError(
                f"{path}: expected a grayscale frame, got a colour image of shape {img.shape}"
            )
    if img.ndim != 2:
        raise RecordingError(f"{path}: expected a 2-D grayscale frame, got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16):
        raise RecordingError(f"{path}: expected an 8- or 16-bit frame, got dtype {img.dtype}")
    return img


class FrameSource:
    """Lazy, random-access frames of one camera: ``len(src)``, ``src[k]`` (native dtype)."""

    path: Path
    shape: tuple[int, int]
    dtype: np.dtype
    #: whether a forked child process may go on reading it (files opened per frame, memory
    #: maps); a decoder with threads of its own is not
    fork_safe: bool = True

    def __len__(self) -> int:
        raise NotImplementedError

    def __getitem__(self, index: int) -> np.ndarray:
        raise NotImplementedError

    @property
    def max_value(self) -> float:
        """The value of full white for this source's dtype."""
        return float(np.iinfo(self.dtype).max)

    def read_float(self, index: int) -> np.ndarray:
        """Frame ``index`` as float32 in [0, 1]."""
        return self[index].astype(np.float32) * np.float32(1.0 / self.max_value)

    def _check_index(self, index: int) -> int:
        n = len(self)
        if not -n <= index < n:
            raise RecordingError(f"{self.path}: frame {index} out of range (0..{n - 1})")
        return index % n


class ImageSequence(FrameSource):
    """One image file per frame (PNG, TIFF, ...), in sorted order."""

    def __init__(self, files: Sequence[Path], pattern: str):
        self.files = list(files)
        self.path = Path(pattern)
        first = read_image(self.files[0])
        self.shape = first.shape
        self.dtype = first.dtype

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> np.ndarray:
        path = self.files[self._check_index(index)]
        img = read_image(path)
        if img.shape != self.shape or img.dtype != self.dtype:
            raise RecordingError(
                f"{path}: expected a {self.shape[1]}x{self.shape[0]} {self.dtype} frame like "
                f"the first, got {img.shape[1] if img.ndim > 1 else '?'}x{img.shape[0]} "
                f"{img.dtype}"
            )
        return img


class MultiPageTiff(FrameSource):
    """All frames of a camera in one multi-page TIFF."""

    def __init__(self, path: Path):
        import tifffile

        self.path = path
        try:
            self._tif = tifffile.TiffFile(path)
            self._n = len(self._tif.pages)
            first = self._tif.pages[0].asarray()
        except Exception as exc:
            raise RecordingError(f"{path}: cannot read TIFF ({exc})") from None
        if first.ndim != 2 or first.dtype not in (np.uint8, np.uint16):
            raise RecordingError(
                f"{path}: expected 8- or 16-bit grayscale pages, got shape {first.shape} "
                f"dtype {first.dtype}"
            )
        self.shape = first.shape
        self.dtype = first.dtype

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, index: int) -> np.ndarray:
        return self._tif.pages[self._check_index(index)].asarray()


def open_frames(spec: str, base: Path, *, context: str) -> FrameSource:
    """Open a camera's frames from a glob (sorted) or a single file, relative to ``base``."""
    pattern = str(base / spec)
    if any(ch in spec for ch in "*?["):
        files = sorted(Path(f) for f in glob.glob(pattern))
        files = [f for f in files if f.suffix.lower() in IMAGE_SUFFIXES]
        if not files:
            folder = Path(pattern).parent
            why = "folder does not exist" if not folder.is_dir() else "no image matches"
            raise RecordingError(f"{context}: frames {spec!r}: {why} ({folder})")
        return ImageSequence(files, pattern)
    path = base / spec
    if not path.exists():
        raise RecordingError(f"{context}: frames {spec!r}: no such file or folder ({path})")
    if path.is_dir():
        return open_frames(str(Path(spec) / "*"), base, context=context)
    suffix = path.suffix.lower()
    if suffix in TIFF_SUFFIXES:
        return MultiPageTiff(path)
    from .sources import MRAW_SUFFIXES, VIDEO_SUFFIXES, MrawFile, VideoFile

    if suffix == ".cine":
        from .cine import CineFile

        return CineFile(path)
    if suffix in MRAW_SUFFIXES:
        return MrawFile(path)
    if suffix in VIDEO_SUFFIXES:
        return VideoFile(path)
    raise RecordingError(
        f"{context}: frames {spec!r}: expected an image glob, a multi-page TIFF, a Photron "
        f".mraw/.cih/.cihx, a Phantom .cine or a video file, got a "
        f"{path.suffix or 'suffix-less'} file"
    )


# -- init points -------------------------------------------------------------------------------
def read_init_points(path: str | Path, camera_names: Sequence[str], *,
                     heights: Sequence[int] | None = None,
                     pixel_origin: str = "top-left") -> dict[str, np.ndarray]:
    """Read init_points.csv (``point,camera,u,v``) -> point -> (n_cameras, 2), NaN if absent.

    A DLTdv ``*xypts.csv`` is read too (:func:`read_xypts`, its first row).
    """
    path = Path(path)
    names = list(camera_names)
    out = {p: np.full((len(names), 2), np.nan) for p in LANDMARKS}
    rows = read_csv_rows(path, what="init points")
    if rows and rows[0] and re.fullmatch(r"pt\d+_cam\d+_[xy]", rows[0][0].strip(), re.I):
        if heights is None:
            raise RecordingError(f"{path}: a DLTdv xypts file needs the image heights")
        return read_xypts(path, len(names), heights)
    if not rows or [c.strip() for c in rows[0]] != ["point", "camera", "u", "v"]:
        raise RecordingError(
            f"{path}: expected header 'point,camera,u,v', got {','.join(rows[0]) if rows else ''!r}"
        )
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 4:
            raise RecordingError(f"{path}: line {lineno}: expected 4 fields, got {len(row)}")
        point, cam, u, v = (c.strip() for c in row)
        if point not in out:
            raise RecordingError(
                f"{path}: line {lineno}: unknown point {point!r}; expected one of {LANDMARKS}"
            )
        if cam not in names:
            raise RecordingError(
                f"{path}: line {lineno}: unknown camera {cam!r}; expected one of {names}"
            )
        try:
            uv = np.array([float(u), float(v)])
        except ValueError:
            raise RecordingError(
                f"{path}: line {lineno}: expected numbers for u and v, got {u!r}, {v!r}"
            ) from None
        i = names.index(cam)
        if pixel_origin != "top-left":
            F = pixel_origin_matrix(pixel_origin, heights[i])
            uv = (F @ np.append(uv, 1.0))[:2]
        out[point][i] = uv
    return out


def read_xypts(path: str | Path, n_cameras: int, heights: Sequence[int], *, row: int = 0
               ) -> dict[str, np.ndarray]:
    """The six init points from row ``row`` of a DLTdv ``*xypts.csv``.

    Columns ``pt{i}_cam{j}_X``, ``pt{i}_cam{j}_Y`` (points 1-6 in the order head, tail,
    left_hinge, left_tip, right_hinge, right_tip; cameras in the calibration's order), one
    row a frame, NaN where a point was not clicked. DLTdv's pixels have their origin at the
    bottom-left (y up, 1-based): they are converted to flytrack's (DESIGN.md).
    Returns point -> (n_cameras, 2).
    """
    path = Path(path)
    cols = [f"pt{i + 1}_cam{j + 1}_{a}" for i in range(len(LANDMARKS))
            for j in range(n_cameras) for a in "XY"]
    data = read_csv_columns(path, cols, what=f"DLTdv xypts file (6 points x {n_cameras} "
                            "cameras)")
    n = len(data[cols[0]])
    if not 0 <= row < n:
        raise RecordingError(f"{path}: expected a row for frame {row}, the file has {n} rows")
    out = {}
    for i, name in enumerate(LANDMARKS):
        pts = np.full((n_cameras, 2), np.nan)
        for j in range(n_cameras):
            x, y = data[f"pt{i + 1}_cam{j + 1}_X"][row], data[f"pt{i + 1}_cam{j + 1}_Y"][row]
            if np.isfinite(x) and np.isfinite(y):
                F = pixel_origin_matrix("bottom-left", heights[j])
                pts[j] = (F @ np.array([x, y, 1.0]))[:2]
        out[name] = pts
    if not any(np.isfinite(v).any() for v in out.values()):
        raise RecordingError(f"{path}: row {row + 1} has no clicked point (all NaN); expected "
                             "the six points of the first frame")
    return out


# -- recording ---------------------------------------------------------------------------------
_TOP_KEYS = {"fps", "calibration", "init_points", "up", "first_frame", "pixel_origin", "cameras"}
_CAMERA_KEYS = {"name", "frames", "background"}


@dataclass
class Recording:
    """A multi-camera recording: calibrated cameras, lazy frames, backgrounds, init points."""

    path: Path
    fps: float
    cameras: list[Camera]
    frames: list[FrameSource]
    background_files: list[Path | None]
    init_points: dict[str, np.ndarray] | None = None
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    first_frame: int = 0
    pixel_origin: str = "top-left"

    @property
    def n_frames(self) -> int:
        return len(self.frames[0])

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def frame(self, camera: int, index: int) -> np.ndarray:
        """Frame ``index`` of camera ``camera`` as float32 in [0, 1]."""
        return self.frames[camera].read_float(index)

    def background(self, camera: int) -> np.ndarray | None:
        """The camera's background image as float32 in [0, 1], or None when not given."""
        path = self.background_files[camera]
        if path is None:
            return None
        img = read_image(path)
        src = self.frames[camera]
        if img.shape != src.shape:
            raise RecordingError(
                f"{path}: expected a background of the frames' size {src.shape[1]}x"
                f"{src.shape[0]}, got {img.shape[1]}x{img.shape[0]}"
            )
        # a background saved like the frames (same container) has the frames' full white
        white = src.max_value if img.dtype == src.dtype else float(np.iinfo(img.dtype).max)
        return img.astype(np.float32) / np.float32(white)


def _toml_error(path: Path, msg: str) -> RecordingError:
    return RecordingError(f"{path}: {msg}")


def load_recording(path: str | Path) -> Recording:
    """Load a recording from its ``recording.toml`` (or the folder that holds it)."""
    path = Path(path)
    if path.is_dir():
        path = path / "recording.toml"
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such recording file") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise RecordingError(f"{path}: not valid TOML ({exc})") from None
    base = path.parent
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise _toml_error(path, f"unknown key {unknown[0]!r}; expected keys {sorted(_TOP_KEYS)}")
    for key in ("fps", "calibration", "cameras"):
        if key not in doc:
            raise _toml_error(path, f"missing required key {key!r}")
    fps = doc["fps"]
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not fps > 0:
        raise _toml_error(path, f"expected 'fps' a positive number, got {fps!r}")
    origin = doc.get("pixel_origin", "top-left")
    if origin not in ("top-left", "bottom-left"):
        raise _toml_error(
            path, f"expected 'pixel_origin' 'top-left' or 'bottom-left', got {origin!r}"
        )
    up = np.asarray(doc.get("up", [0.0, 0.0, 1.0]), dtype=float)
    if up.shape != (3,) or not np.linalg.norm(up) > 0:
        raise _toml_error(path, f"expected 'up' three numbers not all zero, got {doc.get('up')!r}")
    first = doc.get("first_frame", 0)
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise _toml_error(path, f"expected 'first_frame' a whole number >= 0, got {first!r}")
    cams = doc["cameras"]
    if not isinstance(cams, list) or not cams:
        raise _toml_error(path, "expected one or more [[cameras]] tables, got none")
    names, sources, backgrounds = [], [], []
    for i, cam in enumerate(cams, start=1):
        if not isinstance(cam, dict):
            raise _toml_error(path, f"camera {i}: expected a [[cameras]] table, got {cam!r}")
        bad = sorted(set(cam) - _CAMERA_KEYS)
        if bad:
            raise _toml_error(
                path, f"camera {i}: unknown key {bad[0]!r}; expected keys {sorted(_CAMERA_KEYS)}"
            )
        if "frames" not in cam:
            raise _toml_error(path, f"camera {i}: missing required key 'frames'")
        name = str(cam.get("name", f"cam{i}"))
        if name in names:
            raise _toml_error(path, f"camera {i}: duplicate camera name {name!r}")
        names.append(name)
        sources.append(open_frames(str(cam["frames"]), base, context=f"{path} camera {name!r}"))
        bg = cam.get("background")
        if bg is not None:
            bgp = base / bg
            if not bgp.is_file():
                raise _toml_error(path, f"camera {name!r}: background {bg!r} does not exist")
            backgrounds.append(bgp)
        else:
            backgrounds.append(None)
    counts = [len(s) for s in sources]
    if len(set(counts)) != 1:
        detail = ", ".join(f"{n}: {c}" for n, c in zip(names, counts, strict=True))
        raise _toml_error(path, f"expected the same number of frames in every camera, got {detail}")
    if first >= counts[0]:
        raise _toml_error(path, f"first_frame {first} is past the last frame ({counts[0] - 1})")
    sizes = [(s.shape[1], s.shape[0]) for s in sources]
    calib_path = base / str(doc["calibration"])
    cameras = _read_cameras(calib_path, sizes, names, origin, context=path)
    init = None
    if doc.get("init_points") is not None:
        ip = base / str(doc["init_points"])
        init = read_init_points(ip, names, heights=[h for _, h in sizes], pixel_origin=origin)
    return Recording(path=path, fps=float(fps), cameras=cameras, frames=sources,
                     background_files=backgrounds, init_points=init, up=up / np.linalg.norm(up),
                     first_frame=first, pixel_origin=origin)


def _read_cameras(calib_path: Path, sizes, names, origin, *, context: Path) -> list[Camera]:
    """Cameras of a recording from any calibration flytrack reads, checked against it."""
    from dataclasses import replace

    from .calibration import detect_format, read_any_calibration

    fmt = detect_format(calib_path)
    if fmt == "dlt":
        found = read_dlt_csv(calib_path)
        if len(found) != len(names):
            raise RecordingError(
                f"{context}: {calib_path.name} has {len(found)} cameras but recording.toml "
                f"lists {len(names)}")
        return read_calibration(calib_path, sizes=sizes, names=names, pixel_origin=origin)
    if origin != "top-left":
        raise RecordingError(
            f"{context}: pixel_origin {origin!r} applies to DLT files; {calib_path.name} is "
            f"a {fmt} calibration, in top-left pixels")
    found = read_any_calibration(calib_path, sizes=sizes if fmt == "multicamselfcal" else None)
    if len(found) != len(names):
        raise RecordingError(
            f"{context}: {calib_path.name} has {len(found)} cameras but recording.toml lists "
            f"{len(names)}")
    out = []
    for cam, (w, h), name in zip(found, sizes, names, strict=True):
        if (cam.width, cam.height) != (w, h):
            raise RecordingError(
                f"{context}: camera {name!r}: {calib_path.name} is for {cam.width}x{cam.height} "
                f"images, its frames are {w}x{h}"
            )
        out.append(replace(cam, name=name))
    return out


# -- reading ahead ------------------------------------------------------------------------------
def iter_frames(recording: Recording, indices: Sequence[int], *, workers: int = 2,
                ahead: int = 6) -> Iterator[tuple[int, list[np.ndarray]]]:
    """Yield ``(k, [frame of each camera])`` for frame indices, decoded ahead in threads.

    Frames keep their native dtype. Image decoding releases the GIL, so ``workers``
    threads read while the caller computes; at most ``ahead`` frames wait in memory.
    """
    from concurrent.futures import ThreadPoolExecutor

    indices = list(indices)
    n_cam = len(recording.frames)

    def read(k):
        return [recording.frames[c][k] for c in range(n_cam)]

    if workers <= 0:
        for k in indices:
            yield k, read(k)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending = {}
        nxt = 0
        for i, k in enumerate(indices):
            while nxt < len(indices) and nxt <= i + ahead:
                pending[nxt] = pool.submit(read, indices[nxt])
                nxt += 1
            yield k, pending.pop(i).result()


def parse_frame_range(spec: str | None, n_frames: int, *, first: int = 0) -> range:
    """Frames ``A:B`` (B exclusive, either side optional) of a recording, checked.

    ``None`` means from ``first`` (the recording's first_frame) to the end.
    """
    from .errors import InputError

    if spec is None:
        return range(first, n_frames)
    parts = spec.split(":")
    try:
        if len(parts) == 1:
            a = int(parts[0])
            b = a + 1
        elif len(parts) == 2:
            a = int(parts[0]) if parts[0].strip() else first
            b = int(parts[1]) if parts[1].strip() else n_frames
        else:
            raise ValueError
    except ValueError:
        raise InputError(f"--frames: expected A:B (whole numbers), got {spec!r}") from None
    if not 0 <= a < b <= n_frames:
        raise InputError(
            f"--frames: expected 0 <= A < B <= {n_frames} for this recording, got {spec!r}"
        )
    return range(a, b)


def read_csv_rows(path: str | Path, *, what: str) -> list[list[str]]:
    """The rows of a CSV file; a one-line error naming the file when it cannot be read."""
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            return list(csv.reader(fh))
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read {what} ({exc.strerror})") from None


def read_csv_columns(path: str | Path, columns: Sequence[str], *, what: str,
                     text: Sequence[str] = (), optional_text: Sequence[str] = ()
                     ) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV with a header, as float arrays (empty cells are NaN).

    ``what`` names the kind of file in errors ("pose file", "kinematics"). ``text``
    columns (required) and ``optional_text`` columns (when present) come back as lists of
    stripped strings.
    """
    path = Path(path)
    rows = read_csv_rows(path, what=what)
    if not rows:
        raise RecordingError(f"{path}: empty {what}; expected a header and rows")
    header = [c.strip() for c in rows[0]]
    missing = [c for c in (*columns, *text) if c not in header]
    if missing:
        raise RecordingError(f"{path}: missing column {missing[0]!r}; a {what} needs the "
                             f"columns {', '.join((*columns, *text))}")
    idx = [header.index(c) for c in columns]
    out = np.full((len(rows) - 1, len(columns)), np.nan)
    for i, r in enumerate(rows[1:]):
        try:
            out[i] = [float(r[j]) if r[j].strip() else np.nan for j in idx]
        except (ValueError, IndexError):
            raise RecordingError(f"{path}: line {i + 2}: expected numbers in the {what} "
                                 "columns") from None
    result: dict = {c: out[:, k] for k, c in enumerate(columns)}
    for c in (*text, *(c for c in optional_text if c in header)):
        j = header.index(c)
        result[c] = [r[j].strip() if j < len(r) else "" for r in rows[1:]]
    return result


def write_table(path: Path, columns, data: dict | np.ndarray) -> None:
    """Write a CSV with a header; integer columns as integers, floats with 10 digits."""
    if isinstance(data, dict):
        cols = [np.asarray(data[c]) for c in columns]
    else:
        arr = np.asarray(data)
        cols = [arr[:, i] for i in range(arr.shape[1])]
    lines = [",".join(columns)]
    for row in zip(*cols, strict=True):
        cells = []
        for v in row:
            if isinstance(v, bool | np.bool_):
                cells.append(str(int(v)))
            elif isinstance(v, np.integer | int):
                cells.append(str(int(v)))
            elif isinstance(v, str):
                cells.append(v)
            else:
                cells.append("nan" if not np.isfinite(v) else f"{float(v):.10g}")
        lines.append(",".join(cells))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
