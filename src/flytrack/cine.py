"""Vision Research Phantom ``.cine`` files, read from the published file format.

A cine file is little-endian: a 44-byte CINEFILEHEADER (type ``CI``, compression, version,
the first image's trigger-relative number, the image count and the offsets of the next
sections), a BITMAPINFOHEADER (width, height, bits a pixel, image size, and in
``biClrImportant`` the white level), the camera SETUP (frame rate, colour filter array,
the real bit depth; older files have a shorter setup, whose length it states), tagged
blocks, and a table of 64-bit offsets, one an image. Each image starts with an annotation
block whose first 32-bit word is its size; the pixels follow it, rows bottom-up for 8- and
16-bit containers, as in a DIB. Packed 10-bit (4 pixels in 5 bytes) and 12-bit (2 in 3)
frames are stored top-down, most significant bits first.

The file is memory-mapped (random access, and safe in a forked reader). Grey frames only:
a colour file (a Bayer sensor, CFA not 0) or a compressed one is refused
with a clear error rather than read as noise. Frames are read lazily, one at a time, by
offset (random access); the effective bit depth (``RealBPP``, e.g. 12 bits in a 16-bit
container) is the source's full white.

Written here (no maintained reader under a licence compatible with ours reads packed and
legacy files without pulling in an image-processing stack); it is checked against the
raw bytes of real files from two header versions.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .sources import CameraFile, unpack_12bit

__all__ = ["CineFile", "CINE_SUFFIXES", "unpack_10bit"]

CINE_SUFFIXES = {".cine"}
_HEADER = struct.Struct("<2sHHHiIiIIIIQ")  # CINEFILEHEADER, 44 bytes
_BITMAP = struct.Struct("<IiiHHIIiiII")    # BITMAPINFOHEADER, 40 bytes
# byte offsets of the SETUP fields read here (the structure's published layout)
_SETUP_FRAME_RATE_16 = 0   # uint16, the frame rate of old files (65535 when it overflows)
_SETUP_MARK = 140          # "ST"
_SETUP_LENGTH = 142        # uint16, the setup's own length
_SETUP_FRAME_RATE = 768    # uint32
_SETUP_ENABLE_COLOR = 788  # int32 (BOOL)
_SETUP_CFA = 808           # uint32, colour filter array, 0 for a grey sensor
_SETUP_REAL_BPP = 896      # uint32, the sensor's real bit depth
_VERSIONS = (1,)           # CINEFILEHEADER versions read


def unpack_10bit(raw: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixels (uint16) of 10-bit packed bytes: each 5 bytes hold four pixels, MSB first."""
    b = raw.reshape(-1, 5).astype(np.uint16)
    out = np.empty((len(b), 4), np.uint16)
    out[:, 0] = (b[:, 0] << 2) | (b[:, 1] >> 6)
    out[:, 1] = ((b[:, 1] & 0x3F) << 4) | (b[:, 2] >> 4)
    out[:, 2] = ((b[:, 2] & 0x0F) << 6) | (b[:, 3] >> 2)
    out[:, 3] = ((b[:, 3] & 0x03) << 8) | b[:, 4]
    return out.reshape(shape)


class CineFile(CameraFile):
    """A Phantom ``.cine`` recording, grey, read lazily by frame.

    Attributes: ``fps`` (the recorded frame rate), ``first_image_no`` (the first frame's
    number relative to the trigger), ``trigger_frames`` (every frame's), ``effective_bits``,
    ``version`` (of the file header).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            size = self.path.stat().st_size
            self._map = np.memmap(self.path, dtype=np.uint8, mode="r") if size else np.zeros(
                0, np.uint8)
        except (OSError, ValueError) as exc:
            raise RecordingError(f"{self.path}: cannot read ({exc})") from None
        head = self._read(0, _HEADER.size, "file header")
        (kind, header_size, compression, version, _first_movie, _total, first_no, count,
         off_bitmap, off_setup, off_offsets, _trigger) = _HEADER.unpack(head)
        if kind != b"CI":
            raise RecordingError(f"{self.path}: not a Phantom cine file (expected 'CI' at the "
                                 f"start, got {kind!r})")
        if version not in _VERSIONS or header_size != _HEADER.size:
            raise RecordingError(f"{self.path}: unknown cine header version {version} (size "
                                 f"{header_size}); expected version 1, 44 bytes")
        if compression != 0:
            raise RecordingError(f"{self.path}: compression {compression} (colour or raw "
                                 "Bayer frames); expected a grey, uncompressed cine file")
        (_bi_size, width, height, _planes, bit_count, bi_compression, image_size, _xp, _yp,
         _used, white) = _BITMAP.unpack(self._read(off_bitmap, _BITMAP.size, "image header"))
        setup = self._read(off_setup, _SETUP_LENGTH + 2, "setup")
        if setup[_SETUP_MARK:_SETUP_MARK + 2] != b"ST":
            raise RecordingError(f"{self.path}: the setup block lacks its 'ST' mark: not a "
                                 "cine file, or a corrupt one")
        setup_len = struct.unpack_from("<H", setup, _SETUP_LENGTH)[0]
        setup = self._read(off_setup, min(setup_len, off_offsets - off_setup), "setup")

        def field(offset: int, fmt: str):
            if offset + struct.calcsize(fmt) > len(setup):
                return None  # an older, shorter setup
            return struct.unpack_from("<" + fmt, setup, offset)[0]

        cfa = field(_SETUP_CFA, "I") or 0
        color = field(_SETUP_ENABLE_COLOR, "i") or 0
        if cfa != 0 or color or bit_count in (24, 48):
            raise RecordingError(f"{self.path}: a colour cine file (colour filter array {cfa}, "
                                 f"{bit_count} bits a pixel); expected grey frames: export "
                                 "it as grey (Phantom PCC) first")
        rate16 = field(_SETUP_FRAME_RATE_16, "H")
        rate32 = field(_SETUP_FRAME_RATE, "I")
        self.fps = float(rate32 or (rate16 if rate16 and rate16 != 65535 else 0)) or None
        width, height = int(width), abs(int(height))
        if width <= 0 or height <= 0 or count <= 0:
            raise RecordingError(f"{self.path}: expected images, the header says {count} of "
                                 f"{width}x{height}")
        self.shape = (height, width)
        pixels = width * height
        bits = image_size * 8 // pixels if image_size else bit_count
        if bits not in (8, 10, 12, 16):
            raise RecordingError(f"{self.path}: {bits} bits a pixel (biCompression "
                                 f"{bi_compression}); expected 8, 10 or 12 packed, or 16")
        self.bits = int(bits)
        self.dtype = np.dtype(np.uint8 if bits == 8 else np.uint16)
        self._frame_bytes = pixels * bits // 8
        real = field(_SETUP_REAL_BPP, "I")
        if real and 8 <= real <= 16 and (bits != 8 or real == 8):
            self.effective_bits = int(real)
        elif white and (white & (white - 1)) == 0 and white > 1:
            self.effective_bits = int(white).bit_length() - 1
        else:
            self.effective_bits = 8 * self.dtype.itemsize if bits in (8, 16) else bits
        self.version = int(version)
        self.first_image_no = int(first_no)
        self._n = int(count)
        table = self._read(off_offsets, 8 * count, "image offset table")
        self._offsets = np.frombuffer(table, "<u8").astype(np.int64)
        last = int(self._offsets.max()) if len(self._offsets) else 0
        if np.any(self._offsets < off_offsets) or last + 8 > size:
            raise RecordingError(f"{self.path}: an image lies past the end of the file "
                                 f"({size} bytes): truncated?")
        ann = struct.unpack("<I", self._read(last, 4, "image annotation"))[0]
        if last + ann + self._frame_bytes > size:
            raise RecordingError(f"{self.path}: the last image ends past the end of the file "
                                 f"({size} bytes): truncated?")

    def _read(self, offset: int, n: int, what: str) -> bytes:
        data = bytes(self._map[offset:offset + n]) if offset >= 0 else b""
        if len(data) != n:
            raise RecordingError(f"{self.path}: the {what} at byte {offset} is cut short: "
                                 "truncated or not a cine file")
        return data

    @property
    def trigger_frames(self) -> np.ndarray:
        """Every frame's number relative to the trigger (0 at the trigger)."""
        return self.first_image_no + np.arange(self._n)

    def __getitem__(self, index: int) -> np.ndarray:
        k = self._check_index(index)
        start = int(self._offsets[k])
        ann = struct.unpack("<I", self._read(start, 4, f"frame {k}'s annotation"))[0]
        raw = np.asarray(self._map[start + ann:start + ann + self._frame_bytes])
        if len(raw) != self._frame_bytes:
            raise RecordingError(f"{self.path}: frame {k} is cut short: truncated?")
        if self.bits == 10:
            return unpack_10bit(raw, self.shape)
        if self.bits == 12:
            return unpack_12bit(raw, self.shape)
        img = raw.view("<u2").astype(np.uint16) if self.bits == 16 else raw
        return np.ascontiguousarray(img.reshape(self.shape)[::-1])
