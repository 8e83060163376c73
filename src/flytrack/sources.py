"""Camera file formats behind :class:`flytrack.io.FrameSource`: Photron MRAW and video.

- Photron ``.mraw`` with its ``.cih`` or ``.cihx`` header: the header is parsed by pyMRAW
  (``get_cih``); pixels are read lazily, one frame at a time: 8- and 16-bit containers by a
  memory map, 12-bit packed frames (two pixels in three bytes, most significant bits first,
  the layout pyMRAW reads) unpacked by numpy. The effective bit depth of the header (e.g.
  12 bits in a 16-bit container) is the source's full white, so frames are normalised once
  and correctly.
- Video files through PyAV (FFmpeg): frames are located by their presentation time stamps,
  counted from the packets when the file is opened, and decoded from the preceding key
  frame, so random access is exact even where FFmpeg's seeking is not. A lossy codec is
  warned about: compression artefacts move silhouette edges, which tracking measures.

Phantom ``.cine`` files are read by :mod:`flytrack.cine`.
"""

from __future__ import annotations

import threading
import warnings
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .io import FrameSource

__all__ = ["CameraFile", "LOSSLESS_CODECS", "MRAW_SUFFIXES", "VIDEO_SUFFIXES", "MrawFile",
           "VideoFile", "unpack_12bit"]

MRAW_SUFFIXES = {".mraw", ".cih", ".cihx"}
VIDEO_SUFFIXES = {".avi", ".mov", ".mp4", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv", ".webm"}
LOSSLESS_CODECS = {"ffv1", "rawvideo", "png", "huffyuv", "ffvhuff", "utvideo", "qtrle", "tiff",
                   "r210", "v210", "zlib", "lagarith", "magicyuv", "dpx"}


def unpack_12bit(raw: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixels (uint16) of 12-bit packed bytes: each 3 bytes hold two pixels, MSB first."""
    b = raw.reshape(-1, 3).astype(np.uint16)
    out = np.empty((len(b), 2), np.uint16)
    out[:, 0] = (b[:, 0] << 4) | (b[:, 1] >> 4)
    out[:, 1] = ((b[:, 1] & 0x0F) << 8) | b[:, 2]
    return out.reshape(shape)


def _find_pair(path: Path) -> tuple[Path, Path]:
    """The (.cih or .cihx header, .mraw data) pair of a Photron recording."""
    if path.suffix.lower() == ".mraw":
        heads = [path.with_suffix(s) for s in (".cihx", ".cih")]
        head = next((h for h in heads if h.exists()), None)
        if head is None:
            raise RecordingError(f"{path}: no .cihx or .cih header beside the .mraw file")
        return head, path
    data = path.with_suffix(".mraw")
    if not data.exists():
        raise RecordingError(f"{path}: no .mraw file beside the header (expected {data.name})")
    return path, data


class CameraFile(FrameSource):
    """A high-speed camera's own file of ``_n`` frames whose full white is its effective bit
    depth (``effective_bits``), not its container's."""

    _n: int
    effective_bits: int

    @property
    def max_value(self) -> float:
        return float(2 ** self.effective_bits - 1)

    def __len__(self) -> int:
        return self._n


class MrawFile(CameraFile):
    """A Photron FASTCAM recording (``.mraw`` with ``.cih``/``.cihx``), read lazily."""

    def __init__(self, path: str | Path):
        import pyMRAW

        head, data = _find_pair(Path(path))
        self.path = data
        try:
            cih = pyMRAW.get_cih(str(head))
        except Exception as exc:  # pyMRAW raises bare Exceptions and parser errors
            raise RecordingError(f"{head}: cannot read the Photron header ({exc})") from None
        try:
            self._n = int(cih["Total Frame"])
            h, w = int(cih["Image Height"]), int(cih["Image Width"])
            self.bits = int(cih["Color Bit"])
            eff = int(cih.get("EffectiveBit Depth", self.bits))
            side = str(cih.get("EffectiveBit Side", "Lower"))
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"{head}: the header lacks {exc}") from None
        self.fps = float(cih.get("Record Rate(fps)", 0.0)) or None
        self.shape = (h, w)
        if str(cih.get("Color Type", "Mono")).lower() not in ("mono", "0"):
            raise RecordingError(f"{head}: expected a monochrome recording, got colour")
        if self.bits not in (8, 12, 16):
            raise RecordingError(f"{head}: expected 8, 12 or 16 bits a pixel, got {self.bits}")
        self.dtype = np.dtype(np.uint8 if self.bits == 8 else np.uint16)
        self.effective_bits = eff if side.lower().startswith("lower") else 8 * self.dtype.itemsize
        self._frame_bytes = h * w * self.bits // 8
        size = data.stat().st_size
        if size < self._n * self._frame_bytes:
            raise RecordingError(
                f"{data}: expected {self._n} frames of {self._frame_bytes} bytes "
                f"({self._n * self._frame_bytes} bytes), the file has {size}: truncated?")
        self._map = np.memmap(data, dtype=np.uint8, mode="r",
                              shape=(self._n * self._frame_bytes,))

    def __getitem__(self, index: int) -> np.ndarray:
        k = self._check_index(index)
        raw = self._map[k * self._frame_bytes:(k + 1) * self._frame_bytes]
        if self.bits == 12:
            return unpack_12bit(np.asarray(raw), self.shape)
        return np.frombuffer(raw, dtype=self.dtype.newbyteorder("<")).reshape(
            self.shape).astype(self.dtype)


class VideoFile(FrameSource):
    """A video file (PyAV), gray frames at native bit depth, exact random access."""

    fork_safe = False  # FFmpeg's decoder threads do not survive a fork

    def __init__(self, path: str | Path, *, expected_frames: int | None = None):
        import av

        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self._container = av.open(str(self.path))
            stream = self._container.streams.video[0]
        except (av.error.FFmpegError, IndexError, OSError) as exc:
            raise RecordingError(f"{self.path}: cannot open as a video ({exc})") from None
        self._stream = stream
        self.codec = stream.codec_context.name
        rate = stream.average_rate or stream.guessed_rate
        self.fps = float(rate) if rate else None
        # every frame's time stamp, from the packets (no decoding): exact frame count
        pts = [p.pts for p in self._container.demux(stream) if p.pts is not None and p.size]
        self._pts = np.array(sorted(pts), dtype=np.int64)
        if not len(self._pts):
            raise RecordingError(f"{self.path}: the video has no frames")
        if stream.frames and stream.frames != len(self._pts):
            warnings.warn(f"{self.path}: the header says {stream.frames} frames, the file "
                          f"holds {len(self._pts)}; using {len(self._pts)}", stacklevel=2)
        if expected_frames is not None and expected_frames != len(self._pts):
            raise RecordingError(f"{self.path}: expected {expected_frames} frames, the video "
                                 f"holds {len(self._pts)}")
        if self.codec not in LOSSLESS_CODECS:
            warnings.warn(
                f"{self.path}: codec {self.codec!r} is lossy: compression artefacts move "
                "silhouette edges and tracking accuracy suffers; record or convert to a "
                "lossless format (image sequence, MRAW, FFV1)", stacklevel=2)
        self._decoder = None
        self._next = None  # index of the frame the decoder gives next
        self._restart(0)
        try:
            frame = next(f for f in self._decoder if f.pts is not None)
        except (StopIteration, av.error.FFmpegError) as exc:
            raise RecordingError(f"{self.path}: cannot decode the first frame ({exc})") from None
        bits = max((c.bits for c in frame.format.components), default=8)
        self.bits_per_component = bits
        self._gray = "gray16le" if bits > 8 else "gray"
        self.dtype = np.dtype(np.uint16 if bits > 8 else np.uint8)
        self._decoder = None
        self.shape = self[0].shape

    @property
    def max_value(self) -> float:
        return float(2 ** self.bits_per_component - 1) if self.dtype == np.uint16 else 255.0

    def __len__(self) -> int:
        return len(self._pts)

    def _restart(self, k: int) -> None:
        self._container.seek(int(self._pts[k]), stream=self._stream, backward=True,
                             any_frame=False)
        self._decoder = self._container.decode(self._stream)
        self._next = None

    def __getitem__(self, index: int) -> np.ndarray:
        k = self._check_index(index)
        with self._lock:
            if self._decoder is None or self._next is None or k < self._next or \
                    k > self._next + 16:
                self._restart(k)
            target = int(self._pts[k])
            for frame in self._decoder:
                if frame.pts is None:
                    continue
                i = int(np.searchsorted(self._pts, frame.pts))
                self._next = i + 1
                if frame.pts == target:
                    return np.ascontiguousarray(frame.to_ndarray(format=self._gray))
                if frame.pts > target:
                    break
            self._decoder = None
        raise RecordingError(f"{self.path}: frame {k} could not be decoded")
