"""Pinhole cameras, Pluecker rays, triangulation and DLT calibration files.

Conventions (DESIGN.md): ``lambda [u v 1]^T = K [R | t] [X 1]^T`` with ``t = -R C``;
pixel ``(u, v) = (column, row)``, origin at the centre of the top-left pixel, ``v`` down.
The 11 DLT coefficients ``L1..L11`` are ``P / P[2, 3]`` read row by row.

Every function works on many points at once: arrays of shape ``(..., 3)`` or ``(..., 2)``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.linalg

from .errors import CalibrationError, InputError

__all__ = [
    "Camera",
    "mm_per_px_at",
    "camera_from_projection",
    "dlt_from_projection",
    "estimate_projection",
    "load_calibration_toml",
    "pixel_origin_matrix",
    "point_ray_distance",
    "point_ray_residual",
    "projection_from_dlt",
    "read_calibration",
    "read_calibration_toml",
    "read_dlt_csv",
    "triangulate",
    "write_calibration_toml",
    "write_dlt_csv",
]

PIXEL_ORIGINS = ("top-left", "bottom-left")


def _as_matrix(value, shape, name):
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise InputError(f"Expected {name} with shape {shape}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"Expected finite numbers in {name}, got {arr.tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera.

    Parameters
    ----------
    K : (3, 3) array
        Intrinsic matrix, ``K[2, 2] == 1``, positive ``fy``; a negative ``fx`` is a mirrored
        view (a camera that films through a mirror, or whose image is flipped left-right),
        which DLT calibrations of such rigs describe.
    R : (3, 3) array
        Rotation world -> camera (a proper rotation).
    t : (3,) array
        Translation world -> camera, ``t = -R C`` with C the centre in world units (mm).
    width, height : int
        Image size in pixels.
    name : str
        The camera's name (its frame folder in a recording).
    dist : sequence of floats, optional
        Lens distortion, OpenCV's (Bouguet's) coefficients ``k1, k2, p1, p2[, k3]``. Empty:
        none. With distortion, :meth:`project` gives the distorted (recorded) pixel and
        :meth:`rays` undistorts pixels before making rays.
    dist_K : (3, 3) array, optional
        The intrinsic matrix in which ``dist`` is defined, when it is not ``K``
        (MultiCamSelfCal refines its intrinsics apart from its projection matrices):
        ``raw = dist_K . distort(dist_K^-1 . K [R | t] X)``.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    name: str = "cam"
    dist: tuple = ()
    dist_K: np.ndarray | None = None
    _back: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        K = _as_matrix(self.K, (3, 3), f"camera {self.name!r} K")
        R = _as_matrix(self.R, (3, 3), f"camera {self.name!r} R")
        t = _as_matrix(self.t, (3,), f"camera {self.name!r} t")
        if not (abs(K[2, 2] - 1.0) < 1e-9 and K[2, 0] == 0 and K[2, 1] == 0 and K[1, 0] == 0):
            raise CalibrationError(
                f"Expected camera {self.name!r} K upper triangular with K[2,2] = 1, "
                f"got {K.tolist()}"
            )
        if K[0, 0] == 0 or K[1, 1] <= 0:
            raise CalibrationError(
                f"Expected camera {self.name!r} focal lengths fx non-zero (negative: mirrored) "
                f"and fy positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}"
            )
        orth = np.abs(R @ R.T - np.eye(3)).max()
        if orth > 1e-6 or np.linalg.det(R) < 0:
            raise CalibrationError(
                f"Expected camera {self.name!r} R a proper rotation, got det={np.linalg.det(R):.6f}"
                f" and |R R^T - I| = {orth:.2e}"
            )
        for label, value in (("width", self.width), ("height", self.height)):
            if int(value) != value or value <= 0:
                raise CalibrationError(
                    f"Expected camera {self.name!r} {label} a positive whole number of pixels, "
                    f"got {value!r}"
                )
        for attr, arr in (("K", K), ("R", R), ("t", t)):
            arr.setflags(write=False)
            object.__setattr__(self, attr, arr)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        back = R.T @ np.linalg.solve(K, np.eye(3))
        back.setflags(write=False)
        object.__setattr__(self, "_back", back)
        dist = tuple(float(v) for v in np.ravel(np.asarray(self.dist, dtype=float)))
        if len(dist) not in (0, 4, 5) or not np.all(np.isfinite(dist)):
            raise CalibrationError(
                f"Expected camera {self.name!r} distortion k1, k2, p1, p2[, k3] (4 or 5 finite "
                f"numbers), got {list(dist)}")
        if not any(dist):
            dist = ()
        object.__setattr__(self, "dist", dist)
        if self.dist_K is not None or dist:
            dk = K if self.dist_K is None else _as_matrix(self.dist_K, (3, 3),
                                                           f"camera {self.name!r} dist_K")
            dk = np.array(dk)
            dk.setflags(write=False)
            object.__setattr__(self, "dist_K", dk if dist else None)

    @property
    def has_distortion(self) -> bool:
        return bool(self.dist)

    def mm_per_px(self, points_world: np.ndarray) -> np.ndarray:
        """The size (mm) of one pixel at world points (...,) -> (...): the inverse of the
        geometric mean of the projection's two scales there, ``det(J J^T)^(1/4)`` with J
        the 2 x 3 Jacobian of the pixel by the camera-frame point (lens distortion left
        out). For a camera looking at the point along its axis this is ``depth / f``; it
        stays right where a DLT's K is ill-conditioned (a principal point far outside the
        image, a mirrored view)."""
        Xc = self.to_camera(points_world)
        return self.mm_per_px_at(self._ideal(Xc), Xc[..., 2])

    def mm_per_px_at(self, ideal_px: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """:meth:`mm_per_px` of points given by their ideal (undistorted) pixels (..., 2)
        and depths (...)."""
        return mm_per_px_at(self.K, ideal_px, depth)

    @property
    def mirrored(self) -> bool:
        """Whether the view is a mirror image (``fx < 0``)."""
        return bool(self.K[0, 0] < 0)

    def distort(self, ideal: np.ndarray) -> np.ndarray:
        """Ideal (pinhole) pixels (..., 2) -> recorded pixels, through the lens distortion."""
        p = np.asarray(ideal, dtype=float)
        if not self.dist:
            return p
        k1, k2, p1, p2, k3 = (self.dist + (0.0,))[:5]
        Kd = self.dist_K
        x = (p[..., 0] - Kd[0, 2] - Kd[0, 1] * (p[..., 1] - Kd[1, 2]) / Kd[1, 1]) / Kd[0, 0]
        y = (p[..., 1] - Kd[1, 2]) / Kd[1, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([Kd[0, 0] * xd + Kd[0, 1] * yd + Kd[0, 2], Kd[1, 1] * yd + Kd[1, 2]],
                        axis=-1)

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Recorded pixels (..., 2) -> ideal pinhole pixels (OpenCV's iterative inverse)."""
        p = np.asarray(pixels, dtype=float)
        if not self.dist:
            return p
        import cv2

        flat = p.reshape(-1, 1, 2)
        ok = np.all(np.isfinite(flat[:, 0]), axis=1)
        out = np.full(flat.shape, np.nan)
        if ok.any():
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            out[ok] = cv2.undistortPoints(flat[ok], self.dist_K, np.array(self.dist), R=None,
                                          P=self.dist_K, criteria=crit)
        return out.reshape(p.shape)

    # -- derived quantities ------------------------------------------------------------
    @property
    def back_projection(self) -> np.ndarray:
        """``R^T K^-1`` (3, 3): an undistorted pixel [u, v, 1] to its ray's world direction."""
        return self._back

    @property
    def center(self) -> np.ndarray:
        """Camera centre C in world coordinates, ``C = -R^T t``."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """The 3 x 4 projection matrix ``K [R | t]``."""
        return self.K @ np.column_stack([self.R, self.t])

    @property
    def optical_axis(self) -> np.ndarray:
        """Unit viewing direction in world coordinates (the camera's +z)."""
        return self.R[2].copy()

    def with_size(self, width: int, height: int) -> Camera:
        """The same camera with another image size."""
        return Camera(self.K, self.R, self.t, width, height, self.name, self.dist, self.dist_K)

    # -- geometry ----------------------------------------------------------------------
    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., 3)."""
        X = np.asarray(points_world, dtype=float)
        return X @ self.R.T + self.t

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Project world points (..., 3) to pixels (..., 2) (Eq. 12)."""
        return self.project_camera(self.to_camera(points_world))

    def project_camera(self, Xc: np.ndarray) -> np.ndarray:
        """Project camera-frame points (..., 3) (from :meth:`to_camera`) to pixels."""
        ideal = self._ideal(Xc)
        return self.distort(ideal) if self.dist else ideal

    def _ideal(self, Xc: np.ndarray) -> np.ndarray:
        """Ideal (pinhole, undistorted) pixels of camera-frame points (..., 3)."""
        x = Xc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return x[..., :2] / x[..., 2:3]

    def depth(self, points_world: np.ndarray) -> np.ndarray:
        """Depth along the optical axis of world points (..., 3) -> (...)."""
        return self.to_camera(points_world)[..., 2]

    def rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pluecker coordinates of the viewing rays of pixels (..., 2) (Eq. 13).

        Returns ``(n, m)``, each (..., 3): ``n = normalize(R^T K^-1 [e; 1])`` and
        ``m = C x n``.
        """
        e = np.asarray(pixels, dtype=float)
        if e.shape[-1] != 2:
            raise InputError(f"Expected pixels with shape (..., 2), got shape {e.shape}")
        if self.dist:
            e = self.undistort(e)
        eh = np.concatenate([e, np.ones(e.shape[:-1] + (1,))], axis=-1)
        d = eh @ self.back_projection.T
        n = d / np.linalg.norm(d, axis=-1, keepdims=True)
        m = np.cross(self.center, n)
        return n, m

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True where pixels (..., 2) lie inside the image, ``margin`` px from its border."""
        p = np.asarray(pixels, dtype=float)
        u, v = p[..., 0], p[..., 1]
        return (
            (u >= -0.5 + margin)
            & (v >= -0.5 + margin)
            & (u <= self.width - 0.5 - margin)
            & (v <= self.height - 0.5 - margin)
        )

    def __repr__(self) -> str:
        c = self.center
        return (
            f"Camera(name={self.name!r}, {self.width}x{self.height}, "
            f"f=({self.K[0, 0]:.1f}, {self.K[1, 1]:.1f}), C=({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}))"
        )


def mm_per_px_at(K: np.ndarray, ideal_px: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """:meth:`Camera.mm_per_px_at` of points (..., 2) and depths (...) for intrinsic matrices
    ``K`` (3, 3), or one per point (..., 3, 3): points of several cameras in one call."""
    K = np.asarray(K, dtype=float)
    a = ideal_px[..., 0] - K[..., 0, 2]
    b = ideal_px[..., 1] - K[..., 1, 2]
    fx, sk, fy = K[..., 0, 0], K[..., 0, 1], K[..., 1, 1]
    j11 = fx * fx + sk * sk + a * a
    j12 = sk * fy + a * b
    j22 = fy * fy + b * b
    return depth / (j11 * j22 - j12 * j12) ** 0.25


# -- Pluecker lines ----------------------------------------------------------------------------
def point_ray_residual(points: np.ndarray, n: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Residual vector ``X x n - m`` of points and Pluecker lines (Eq. 14), broadcast (..., 3).

    Its norm is the Euclidean distance of X to the line when ``|n| = 1``.
    """
    return np.cross(points, n) - m


def point_ray_distance(points: np.ndarray, n: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Distance ``|X x n - m|`` of points to Pluecker lines (Eq. 14), broadcast (...)."""
    return np.linalg.norm(point_ray_residual(points, n, m), axis=-1)


# -- triangulation -----------------------------------------------------------------------------
def triangulate(
    cameras: list[Camera] | tuple[Camera, ...], pixels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear (DLT) triangulation of points seen in two or more cameras.

    Parameters
    ----------
    cameras : sequence of Camera, length C
    pixels : (C, N, 2) array
        Pixel of each point in each camera; NaN where a camera did not see the point.

    Returns
    -------
    points : (N, 3) array
        World points; NaN for a point seen in fewer than two cameras.
    reprojection_error : (N,) array
        Mean distance in pixels between the given pixels and the reprojected point.
    """
    x = np.asarray(pixels, dtype=float)
    if x.ndim != 3 or x.shape[0] != len(cameras) or x.shape[2] != 2:
        raise InputError(
            f"Expected pixels with shape ({len(cameras)}, N, 2) for {len(cameras)} cameras, "
            f"got shape {x.shape}"
        )
    P = np.stack([cam.P for cam in cameras])  # (C, 3, 4)
    # normalise each camera's P so that the rows have comparable scale
    P = P / np.linalg.norm(P[:, 2, :3], axis=1)[:, None, None]
    seen = np.all(np.isfinite(x), axis=2)  # (C, N)
    xs = np.where(seen[..., None], x, 0.0)
    # rows u P3 - P1 and v P3 - P2, for every camera and point: (N, 2C, 4)
    rows_u = xs[..., 0:1] * P[:, None, 2, :] - P[:, None, 0, :]
    rows_v = xs[..., 1:2] * P[:, None, 2, :] - P[:, None, 1, :]
    A = np.concatenate([rows_u, rows_v], axis=0) * np.concatenate([seen, seen])[..., None]
    A = np.transpose(A, (1, 0, 2))
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        points = Xh[:, :3] / Xh[:, 3:4]
    enough = seen.sum(axis=0) >= 2
    points[~enough] = np.nan
    reproj = np.stack([cam.project(points) for cam in cameras])  # (C, N, 2)
    err = np.linalg.norm(reproj - x, axis=2)
    with np.errstate(invalid="ignore"):
        mean_err = np.where(
            enough, np.nansum(np.where(seen, err, 0.0), axis=0) / np.maximum(seen.sum(0), 1), np.nan
        )
    return points, mean_err


# -- DLT and projection matrices ---------------------------------------------------------------
def _normalising_transform(points: np.ndarray) -> np.ndarray:
    """Hartley normalisation: centroid to 0, mean distance to sqrt(dim)."""
    dim = points.shape[1]
    c = points.mean(axis=0)
    d = np.linalg.norm(points - c, axis=1).mean()
    s = math.sqrt(dim) / d if d > 0 else 1.0
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * c
    return T


def estimate_projection(points_world: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Estimate a 3 x 4 projection matrix from >= 6 3D-2D correspondences.

    The normalised linear DLT (Hartley & Zisserman, Alg. 7.1): points and pixels are
    normalised, the homogeneous system is solved by SVD, and the result denormalised.
    The returned P is scaled so that ``P[2, 3] == 1`` (the DLT convention) when possible.
    """
    X = np.asarray(points_world, dtype=float)
    x = np.asarray(pixels, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3 or x.shape != (X.shape[0], 2):
        raise InputError(
            f"Expected points (N, 3) and pixels (N, 2), got shapes {X.shape} and {x.shape}"
        )
    ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(x), axis=1)
    X, x = X[ok], x[ok]
    if X.shape[0] < 6:
        raise CalibrationError(
            f"Expected at least 6 finite 3D-2D correspondences for a DLT, got {X.shape[0]}"
        )
    T3 = _normalising_transform(X)
    T2 = _normalising_transform(x)
    Xn = np.column_stack([X, np.ones(len(X))]) @ T3.T
    xn = np.column_stack([x, np.ones(len(x))]) @ T2.T
    n = len(X)
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xn
    A[0::2, 8:12] = -xn[:, 0:1] * Xn
    A[1::2, 4:8] = Xn
    A[1::2, 8:12] = -xn[:, 1:2] * Xn
    _, s, vt = np.linalg.svd(A)
    if s[-2] < 1e-12 * s[0]:
        raise CalibrationError(
            "Expected 3D points in general position for a DLT (not all on a plane or a line), "
            "got a degenerate set"
        )
    Pn = vt[-1].reshape(3, 4)
    P = np.linalg.solve(T2, Pn) @ T3
    if abs(P[2, 3]) > 1e-12 * np.abs(P).max():
        P = P / P[2, 3]
    return P


def dlt_from_projection(P: np.ndarray) -> np.ndarray:
    """The 11 DLT coefficients L1..L11 of a projection matrix (``P / P[2, 3]``)."""
    P = _as_matrix(P, (3, 4), "projection matrix P")
    if abs(P[2, 3]) < 1e-12 * np.abs(P).max():
        raise CalibrationError(
            "Expected a projection matrix with P[2,3] != 0 for DLT coefficients (the world "
            "origin must not lie in the camera's principal plane), got P[2,3] = 0"
        )
    return (P / P[2, 3]).ravel()[:11]


def projection_from_dlt(coefficients: np.ndarray) -> np.ndarray:
    """The 3 x 4 projection matrix of 11 DLT coefficients."""
    L = np.asarray(coefficients, dtype=float).ravel()
    if L.shape != (11,):
        raise CalibrationError(f"Expected 11 DLT coefficients, got {L.size}")
    return np.append(L, 1.0).reshape(3, 4)


def camera_from_projection(P: np.ndarray, width: int, height: int, name: str = "cam",
                           *, front=(0.0, 0.0, 0.0)) -> Camera:
    """Decompose ``P = s K [R | t]`` by RQ decomposition into a :class:`Camera`.

    ``P`` and ``-P`` project alike; of the two, the camera is the one that sees the point
    ``front`` (default the world origin, which calibrations place in the volume they
    calibrate) in front of it. When that needs a left-handed ``M = P[:, :3]`` (det < 0),
    the view is a mirror image and ``K[0, 0]`` is negative; else K has a positive diagonal.
    R is always a proper rotation; K is normalised to ``K[2, 2] = 1``.
    """
    P = _as_matrix(P, (3, 4), "projection matrix P")
    M = P[:, :3]
    if abs(np.linalg.det(M)) < 1e-12 * np.abs(M).max() ** 3:
        raise CalibrationError(
            f"Expected camera {name!r} projection matrix with an invertible left 3x3 block, "
            "got a singular one"
        )
    w = float(P[2] @ np.r_[np.asarray(front, float), 1.0])
    if w < 0:  # the sign of P that puts ``front`` at a positive third coordinate
        P = -P
        M = P[:, :3]
    K, R = scipy.linalg.rq(M)
    S = np.diag(np.sign(np.diag(K)))
    K = K @ S
    R = S @ R
    if np.linalg.det(R) < 0:  # a mirror image: the u axis reversed, R proper
        F = np.diag([-1.0, 1.0, 1.0])
        K = K @ F
        R = F @ R
    scale = K[2, 2]
    K = K / scale
    t = np.linalg.solve(K, P[:, 3]) / scale
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    K[2, 2] = 1.0
    # re-orthonormalise R against rounding (polar decomposition)
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    return Camera(K, R, t, width, height, name)


def pixel_origin_matrix(origin: str, height: int) -> np.ndarray:
    """3 x 3 map from pixels in ``origin`` convention to flytrack's top-left convention.

    ``"top-left"``: the identity. ``"bottom-left"``: DLTdv's and easyWand's convention
    (MATLAB pixel centres from 1, y up from the bottom row): ``u = x - 1``, ``v = H - y``.
    """
    if origin == "top-left":
        return np.eye(3)
    if origin == "bottom-left":
        return np.array([[1.0, 0.0, -1.0], [0.0, -1.0, float(height)], [0.0, 0.0, 1.0]])
    raise InputError(f"Expected pixel_origin one of {PIXEL_ORIGINS}, got {origin!r}")


# -- files -------------------------------------------------------------------------------------
def read_dlt_csv(path: str | Path) -> np.ndarray:
    """Read a DLT coefficient CSV: 11 rows, one column per camera, no header.

    Returns an (n_cameras, 11) array.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read DLT file ({exc.strerror})") from None
    rows = [line.strip() for line in text.splitlines() if line.strip()]
    if len(rows) != 11:
        raise CalibrationError(
            f"{path}: expected 11 rows of DLT coefficients (one column per camera), "
            f"got {len(rows)} rows"
        )
    table = []
    for i, line in enumerate(rows, start=1):
        cells = [c.strip() for c in line.replace(";", ",").split(",")]
        try:
            table.append([float(c) for c in cells])
        except ValueError:
            raise CalibrationError(
                f"{path}: expected numbers in DLT row {i}, got {line[:60]!r}"
            ) from None
    widths = {len(r) for r in table}
    if len(widths) != 1:
        raise CalibrationError(
            f"{path}: expected the same number of columns in every DLT row, got {sorted(widths)}"
        )
    arr = np.array(table, dtype=float).T
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{path}: expected finite DLT coefficients, got NaN or inf")
    return arr


def write_dlt_csv(path: str | Path, coefficients: np.ndarray) -> None:
    """Write (n_cameras, 11) DLT coefficients as 11 rows, one column per camera.

    Numbers are written with 17 significant digits, so reading them back is exact.
    """
    L = np.asarray(coefficients, dtype=float)
    if L.ndim != 2 or L.shape[1] != 11:
        raise InputError(f"Expected DLT coefficients with shape (n_cameras, 11), got {L.shape}")
    lines = [",".join(repr(float(v)) for v in row) for row in L.T]
    _write_text_atomic(Path(path), "\n".join(lines) + "\n")


def write_calibration_toml(path: str | Path, cameras: list[Camera]) -> None:
    """Write flytrack's ``calibration.toml``: K, R, t and image size per camera."""

    def arr(a):
        a = np.asarray(a)
        if a.ndim == 1:
            return "[" + ", ".join(repr(float(v)) for v in a) + "]"
        return "[" + ", ".join(arr(r) for r in a) + "]"

    parts = ["# flytrack calibration: lambda [u v 1]^T = K [R | t] [X 1]^T, pixels top-left\n"]
    for cam in cameras:
        parts.append(
            f"[[cameras]]\nname = {_toml_str(cam.name)}\nwidth = {cam.width}\n"
            f"height = {cam.height}\nK = {arr(cam.K)}\nR = {arr(cam.R)}\nt = {arr(cam.t)}\n\n"
        )
    _write_text_atomic(Path(path), "".join(parts))


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


_TOML_CAMERA_KEYS = {"name", "width", "height", "K", "R", "t"}


def load_calibration_toml(path: str | Path) -> dict:
    """The parsed TOML of a calibration file; one-line errors for unreadable or bad TOML."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read calibration ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML ({exc})") from None


def read_calibration_toml(path: str | Path) -> list[Camera]:
    """Read flytrack's ``calibration.toml`` (see :func:`write_calibration_toml`)."""
    path = Path(path)
    doc = load_calibration_toml(path)
    extra = set(doc) - {"cameras"}
    if extra:
        raise CalibrationError(f"{path}: unknown key {sorted(extra)[0]!r}; expected 'cameras'")
    cams = doc.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise CalibrationError(f"{path}: expected one or more [[cameras]] tables, got none")
    out = []
    for i, c in enumerate(cams, start=1):
        unknown = set(c) - _TOML_CAMERA_KEYS - {"dist", "dist_K"}
        if unknown:
            raise CalibrationError(
                f"{path}: camera {i} has unknown key {sorted(unknown)[0]!r}; "
                f"expected {sorted(_TOML_CAMERA_KEYS | {'dist', 'dist_K'})}"
            )
        missing = _TOML_CAMERA_KEYS - set(c)
        if missing:
            raise CalibrationError(f"{path}: camera {i} is missing key {sorted(missing)[0]!r}")
        try:
            out.append(Camera(c["K"], c["R"], c["t"], c["width"], c["height"], str(c["name"]),
                              tuple(c.get("dist", ())), c.get("dist_K")))
        except (InputError, CalibrationError) as exc:
            raise CalibrationError(f"{path}: camera {i}: {exc}") from None
    return out


def read_calibration(
    path: str | Path,
    *,
    sizes: list[tuple[int, int]] | None = None,
    names: list[str] | None = None,
    pixel_origin: str = "top-left",
) -> list[Camera]:
    """Read a DLT CSV or a calibration.toml into cameras.

    A DLT file carries no image size, so ``sizes`` ((width, height) per camera) is needed
    for it; ``pixel_origin`` says in which pixel convention its coefficients were made.
    """
    path = Path(path)
    if path.suffix.lower() == ".toml":
        cams = read_calibration_toml(path)
        if pixel_origin != "top-left":
            raise CalibrationError(
                f"{path}: a calibration.toml is in top-left pixels; got pixel_origin "
                f"{pixel_origin!r}"
            )
        return cams
    L = read_dlt_csv(path)
    if sizes is None or len(sizes) != len(L):
        raise CalibrationError(
            f"{path}: expected an image size for each of its {len(L)} cameras, got "
            f"{0 if sizes is None else len(sizes)}"
        )
    names = names or [f"cam{i + 1}" for i in range(len(L))]
    out = []
    for i, (coef, (w, h), nm) in enumerate(zip(L, sizes, names, strict=True), start=1):
        P = pixel_origin_matrix(pixel_origin, h) @ projection_from_dlt(coef)
        try:
            out.append(camera_from_projection(P, w, h, nm))
        except (InputError, CalibrationError) as exc:
            raise CalibrationError(f"{path}: camera {i} ({nm}): {exc}") from None
    return out


def _write_text_atomic(path: Path, text: str) -> None:
    from .io import atomic_path  # local import: io imports this module

    with atomic_path(path) as tmp:
        tmp.write_text(text)
