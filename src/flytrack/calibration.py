"""Calibration files labs have: DLT CSV (easyWand, DLTdv, Argus), MultiCamSelfCal output,
anipose/OpenCV ``calibration.toml``, and flytrack's own ``calibration.toml``.

- DLT CSV: 11 rows, one column per camera; no image size, no distortion; the pixel origin
  of the tool that made it (DLTdv and easyWand: ``bottom-left``) is converted.
- MultiCamSelfCal (Svoboda et al. 2005): ``camera{i}.Pmat.cal`` (3 x 4 P, in undistorted
  pixels) and, when present, ``basename{i}.rad`` (refined K and Bouguet's kc1..kc4 =
  k1, k2, p1, p2) and ``Res.dat`` (width and height per camera). Its distortion is defined
  in the .rad intrinsics, which are kept beside P's own (``Camera.dist_K``).
- anipose/aniposelib (OpenCV model): tables ``[cam_0]`` ... with ``name``, ``size``,
  ``matrix`` (K), ``distortions`` (k1, k2, p1, p2, k3), ``rotation`` (a Rodrigues vector)
  and ``translation``, world -> camera.
- flytrack's ``calibration.toml``: ``[[cameras]]`` with name, width, height, K, R, t, and
  optionally ``dist`` and ``dist_K``.
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import (
    Camera,
    _toml_str,
    _write_text_atomic,
    camera_from_projection,
    dlt_from_projection,
    load_calibration_toml,
    pixel_origin_matrix,
    read_calibration,
    read_calibration_toml,
    write_dlt_csv,
)
from .errors import CalibrationError, InputError

__all__ = ["FORMATS", "detect_format", "read_anipose_toml", "read_any_calibration",
           "read_multicamselfcal", "write_anipose_toml", "write_any_calibration",
           "write_flytrack_toml"]

FORMATS = ("dlt", "anipose", "flytrack", "multicamselfcal")


def _arr(a) -> str:
    a = np.asarray(a)
    if a.ndim == 1:
        return "[" + ", ".join(repr(float(v)) for v in a) + "]"
    return "[" + ", ".join(_arr(r) for r in a) + "]"


def detect_format(path: str | Path) -> str:
    """The format of a calibration file or folder (FORMATS), from its name and content."""
    path = Path(path)
    if path.is_dir() or path.name.endswith(".Pmat.cal"):
        return "multicamselfcal"
    if path.suffix.lower() == ".toml":
        doc = load_calibration_toml(path)
        if "cameras" in doc:
            return "flytrack"
        if any(re.fullmatch(r"cam_\d+", k) for k in doc):
            return "anipose"
        raise CalibrationError(f"{path}: expected [[cameras]] (flytrack) or [cam_0] ... "
                               f"(anipose) tables, got {sorted(doc)[:3]}")
    return "dlt"


def _read_rad(path: Path) -> tuple[np.ndarray, tuple]:
    vals = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            try:
                vals[k.strip()] = float(v)
            except ValueError:
                raise CalibrationError(f"{path}: expected 'name = number', got {line!r}") from None
    try:
        K = np.array([[vals[f"K{r}{c}"] for c in (1, 2, 3)] for r in (1, 2, 3)])
        kc = tuple(vals[f"kc{i}"] for i in (1, 2, 3, 4))
    except KeyError as exc:
        raise CalibrationError(f"{path}: missing {exc.args[0]}") from None
    return K, kc


def read_multicamselfcal(path: str | Path, *, sizes=None, names=None) -> list[Camera]:
    """Cameras of a MultiCamSelfCal result folder (or one of its ``camera{i}.Pmat.cal``)."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    pfiles = sorted(folder.glob("camera*.Pmat.cal"),
                    key=lambda p: int(re.findall(r"\d+", p.name)[0]))
    if not pfiles:
        raise CalibrationError(f"{folder}: no camera{{i}}.Pmat.cal files (MultiCamSelfCal)")
    res = folder / "Res.dat"
    if sizes is None:
        if not res.exists():
            raise CalibrationError(f"{folder}: no Res.dat with the image sizes; give the sizes")
        sizes = [tuple(int(v) for v in line.split()[:2])
                 for line in res.read_text().splitlines() if line.strip()]
    cams = []
    for k, pf in enumerate(pfiles):
        i = int(re.findall(r"\d+", pf.name)[0])
        try:
            P = np.loadtxt(pf)
        except ValueError:
            raise CalibrationError(f"{pf}: expected a 3 x 4 matrix of numbers") from None
        if P.shape != (3, 4):
            raise CalibrationError(f"{pf}: expected a 3 x 4 matrix, got shape {P.shape}")
        if k >= len(sizes):
            raise CalibrationError(f"{res}: no image size for camera {i}")
        w, h = sizes[k]
        name = names[k] if names else f"cam{i}"
        cam = camera_from_projection(P, w, h, name)
        rad = folder / f"basename{i}.rad"
        if rad.exists():
            Kd, kc = _read_rad(rad)
            cam = replace(cam, dist=kc, dist_K=Kd)
        cams.append(cam)
    return cams


def read_anipose_toml(path: str | Path) -> list[Camera]:
    """Cameras of an anipose/aniposelib ``calibration.toml`` (OpenCV model)."""
    path = Path(path)
    doc = load_calibration_toml(path)
    keys = sorted((k for k in doc if re.fullmatch(r"cam_\d+", k)), key=lambda k: int(k[4:]))
    cams = []
    for k in keys:
        c = doc[k]
        try:
            w, h = (int(v) for v in c["size"])
            R = Rotation.from_rotvec(np.asarray(c["rotation"], float)).as_matrix()
            cams.append(Camera(np.asarray(c["matrix"], float), R,
                               np.asarray(c["translation"], float), w, h,
                               str(c.get("name", k)), tuple(c.get("distortions", ()))))
        except KeyError as exc:
            raise CalibrationError(f"{path}: [{k}] is missing {exc.args[0]!r}") from None
        except (InputError, CalibrationError, ValueError, TypeError) as exc:
            raise CalibrationError(f"{path}: [{k}]: {exc}") from None
    return cams


def _check_plain_k(cams: list[Camera], fmt: str, path: Path) -> None:
    for c in cams:
        if c.dist and not np.allclose(c.dist_K, c.K):
            raise CalibrationError(
                f"{path}: camera {c.name!r} has distortion defined in other intrinsics than "
                f"its K (MultiCamSelfCal); the {fmt} format cannot hold that; write "
                "flytrack's calibration.toml instead")


def write_anipose_toml(path: str | Path, cams: list[Camera]) -> None:
    """Write an anipose/aniposelib ``calibration.toml``."""
    path = Path(path)
    _check_plain_k(cams, "anipose", path)
    parts = []
    for i, c in enumerate(cams):
        rvec = Rotation.from_matrix(c.R).as_rotvec()
        dist = (tuple(c.dist) + (0.0,) * 5)[:5]
        parts.append(f"[cam_{i}]\nname = {_toml_str(c.name)}\nsize = [{c.width}, {c.height}]\n"
                     f"matrix = {_arr(c.K)}\ndistortions = {_arr(dist)}\n"
                     f"rotation = {_arr(rvec)}\ntranslation = {_arr(c.t)}\n\n")
    parts.append("[metadata]\nadjusted = false\nerror = 0.0\n")
    _write_text_atomic(path, "".join(parts))


def write_flytrack_toml(path: str | Path, cams: list[Camera]) -> None:
    """Write flytrack's ``calibration.toml`` (with distortion when the cameras have it)."""
    parts = ["# flytrack calibration: lambda [u v 1]^T = K [R | t] [X 1]^T, pixels top-left;\n"
             "# dist (k1, k2, p1, p2[, k3]) is defined in dist_K\n"]
    for c in cams:
        parts.append(f"[[cameras]]\nname = {_toml_str(c.name)}\nwidth = {c.width}\n"
                     f"height = {c.height}\nK = {_arr(c.K)}\nR = {_arr(c.R)}\nt = {_arr(c.t)}\n")
        if c.dist:
            parts.append(f"dist = {_arr(c.dist)}\ndist_K = {_arr(c.dist_K)}\n")
        parts.append("\n")
    _write_text_atomic(Path(path), "".join(parts))


def read_any_calibration(path: str | Path, *, sizes=None, names=None,
                         pixel_origin: str = "top-left") -> list[Camera]:
    """Cameras from any supported calibration (format detected, see the module)."""
    path = Path(path)
    if not path.exists():
        raise CalibrationError(f"{path}: no such calibration file or folder")
    fmt = detect_format(path)
    if fmt != "dlt" and pixel_origin != "top-left":
        raise CalibrationError(f"{path}: pixel_origin {pixel_origin!r} applies to DLT files "
                               f"only; a {fmt} calibration is in its own convention")
    if fmt == "dlt":
        return read_calibration(path, sizes=sizes, names=names, pixel_origin=pixel_origin)
    if fmt == "multicamselfcal":
        cams = read_multicamselfcal(path, sizes=sizes, names=names)
    elif fmt == "anipose":
        cams = read_anipose_toml(path)
    else:
        cams = read_calibration_toml(path)
    if names:
        if len(names) != len(cams):
            raise CalibrationError(f"{path}: has {len(cams)} cameras, expected {len(names)}")
        cams = [replace(c, name=n) for c, n in zip(cams, names, strict=True)]
    return cams


def write_any_calibration(path: str | Path, cams: list[Camera], fmt: str, *,
                          pixel_origin: str = "top-left") -> None:
    """Write cameras in format ``fmt`` (dlt, anipose or flytrack)."""
    path = Path(path)
    if fmt == "dlt":
        bad = [c.name for c in cams if c.dist]
        if bad:
            raise CalibrationError(f"{path}: a DLT file has no lens distortion, camera "
                                   f"{bad[0]!r} has some; write anipose or flytrack TOML")
        write_dlt_csv(path, np.stack([dlt_from_projection(
            np.linalg.inv(pixel_origin_matrix(pixel_origin, c.height)) @ c.P) for c in cams]))
    elif fmt == "anipose":
        write_anipose_toml(path, cams)
    elif fmt == "flytrack":
        write_flytrack_toml(path, cams)
    else:
        raise InputError(f"Expected a format to write among dlt, anipose, flytrack, got {fmt!r}")
