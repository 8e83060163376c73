"""The generative fly model: B-spline body, head and wings on a quaternion kinematic chain.

As the paper's "Geometric model" (Fig. 3): the body (thorax + abdomen) is a width profile
``R(u)`` revolved about a centreline ``C(u)`` that lies in the body's x-z plane (a cubic
B-spline with five control points), with an elliptical cross-section 20 % wider laterally
than dorso-ventrally; the head is built the same way about the x axis; each wing is a
closed planar cubic B-spline with 20 control points. The wings hang on spherical joints
at ``T_bw`` (Eqs. 5-6): ``X' = Rb (Rw X + T_bw) + T``.

Frames (DESIGN.md): body x forward, y right, z down, origin at the body's centre, which
flytrack takes as the midpoint of the head tip and the tail tip. Wing frames: chord along
+x (leading edge), span along +y for the right wing and -y for the left, hinge at 0.

State ``p = [T (3), Qb (4), Qlw (4), Qrw (4)]``, quaternions scalar-last ``[x, y, z, w]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache

import numpy as np
from scipy.interpolate import BSpline
from scipy.spatial.transform import Rotation

from .errors import InputError

__all__ = [
    "PARTS",
    "STATE_SIZE",
    "FlyModel",
    "FlyShape",
    "PartGeometry",
    "identity_state",
    "split_state",
    "wing_spans",
    "make_state",
    "normalize_state",
    "align_state",
    "body_turn_deg",
]

STATE_SIZE = 15
PARTS = ("body", "head", "left_wing", "right_wing")
WING_SIDES = {"left_wing": -1.0, "right_wing": 1.0}


# -- state helpers -----------------------------------------------------------------------------
def check_state(p, name: str = "pose") -> np.ndarray:
    """Validate a state of shape (..., 15) and return it as a float array."""
    arr = np.asarray(p, dtype=float)
    if arr.shape[-1:] != (STATE_SIZE,):
        raise InputError(f"Expected {name} with shape (..., 15), got shape {arr.shape}")
    return arr


def split_state(p) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``p (..., 15) -> T (..., 3), Qb, Qlw, Qrw (..., 4)``."""
    p = check_state(p)
    return p[..., 0:3], p[..., 3:7], p[..., 7:11], p[..., 11:15]


def make_state(T, qb, qlw, qrw) -> np.ndarray:
    """Concatenate translation and three scalar-last quaternions into a state (..., 15)."""
    return np.concatenate(
        [np.asarray(T, float), np.asarray(qb, float), np.asarray(qlw, float),
         np.asarray(qrw, float)],
        axis=-1,
    )


def identity_state() -> np.ndarray:
    """The state with the body at the origin and every rotation the identity."""
    q = [0.0, 0.0, 0.0, 1.0]
    return make_state([0.0, 0.0, 0.0], q, q, q)


QUAT_SLICES = (slice(3, 7), slice(7, 11), slice(11, 15))
WING_SLICES = {"left_wing": slice(7, 11), "right_wing": slice(11, 15)}  # in a state


def normalize_state(p) -> np.ndarray:
    """Constraint ``w1`` of the paper: every quaternion to unit length.

    Signs are kept (q and -q are the same rotation): a filter's sigma points must stay on
    the same side as their mean; see :func:`align_state`.
    """
    p = check_state(p).copy()
    q = p[..., 3:].reshape(p.shape[:-1] + (3, 4))  # the three quaternions, a view of p
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return p


def align_state(p, ref) -> np.ndarray:
    """``p`` with each quaternion's sign chosen to lie on ``ref``'s side (dot >= 0)."""
    p = check_state(p).copy()
    ref = check_state(ref, "reference pose")
    q = p[..., 3:].reshape(p.shape[:-1] + (3, 4))  # the three quaternions, a view of p
    dot = np.sum(q * ref[..., 3:].reshape(ref.shape[:-1] + (3, 4)), axis=-1, keepdims=True)
    np.negative(q, out=q, where=dot < 0)
    return p


def body_turn_deg(a, b) -> float:
    """Angle (deg) between the body rotations of two states (15,)."""
    return float(np.rad2deg((Rotation.from_quat(np.asarray(a, float)[3:7]).inv()
                             * Rotation.from_quat(np.asarray(b, float)[3:7])).magnitude()))


def wing_spans(q: np.ndarray) -> np.ndarray:
    """The span direction (the rotation's y column) of wing quaternions (N, 4), (N, 3)."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.ascontiguousarray(np.column_stack(
        [2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w)]))


def wing_turn_deg(a, b) -> float:
    """The larger of the angles (deg) between the two states' (15,) wing rotations."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    qa, qb = np.stack([a[7:11], a[11:15]]), np.stack([b[7:11], b[11:15]])
    d = (Rotation.from_quat(qa).inv() * Rotation.from_quat(qb)).magnitude()
    return float(np.rad2deg(d.max()))


def rotations(q) -> Rotation:
    """A scipy Rotation of quaternions of any leading shape (flattened)."""
    q = np.asarray(q, dtype=float)
    return Rotation.from_quat(q.reshape(-1, 4))


def rotation_matrices(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of scalar-last quaternions (..., 4) (Eq. 4), each
    normalised first (compiled: the tracker asks for them thousands of times a frame)."""
    from .kernels import quat_matrices

    q = np.asarray(q, dtype=float)
    R, ok = quat_matrices(np.ascontiguousarray(q.reshape(-1, 4)))
    if not ok:  # scipy's error (or NaN matrices) for quaternions without a direction
        return rotations(q).as_matrix().reshape(q.shape[:-1] + (3, 3))
    return R.reshape(q.shape[:-1] + (3, 3))


# -- the shape ---------------------------------------------------------------------------------
def _default_wing_outline() -> np.ndarray:
    """20 control points (chord x, span y) of a right Drosophila wing, hinge at 0, mm."""
    tau = np.linspace(0.0, 2.0 * np.pi, 20, endpoint=False) + np.pi / 20
    span = 2.40
    s = 0.5 * span * (1.0 - np.cos(tau))  # hinge (tau=0) to tip (tau=pi) and back
    base = (s / span) ** 0.45
    # leading edge (sin > 0) is straighter and closer to the span axis than the trailing edge
    half = np.where(np.sin(tau) > 0, 0.40, 0.85) * base
    x = half * np.sin(tau)
    return np.column_stack([x, s])


@dataclass(frozen=True)
class FlyShape:
    """Shape parameters of the fly model, in millimetres in the body frame.

    The defaults describe a female *Drosophila melanogaster*: total length (head tip to
    abdomen tip) 2.5 mm, body width about 1.0 mm, head width about 0.7 mm, wing length
    (hinge to tip) 2.4 mm with a maximum chord near 0.95 mm (wing area 1.6 mm^2),
    hinges on the dorsal thorax. These are rounded typical values for 3-day-old females
    reported in the flight literature (e.g. Lehmann & Dickinson 1997; Fry et al. 2005);
    they are a starting point that initialization refines to the animal, not a
    measurement of the paper's mesh, which is not public.

    Parameters
    ----------
    centerline : (5, 2)
        Control points (x, z) of the body centreline ``C(u)``, tail (u = 0) to the front
        of the thorax (u = 1).
    body_radius : (K,)
        Control values of the dorso-ventral radius profile ``R(u)`` along the centreline.
    lateral_ratio : float
        Lateral / dorso-ventral radius of the elliptical cross-section (1.2 in the paper).
    head_start, head_length : float
        x of the back of the head and its length along the body x axis.
    head_z : float
        z of the head's axis.
    head_radius : (K,)
        Control values of the head's radius profile ``R_h(u)``.
    wing_outline : (20, 2)
        Control points (chord x, span y) of the right wing's closed outline in its frame.
    hinge : (3,)
        ``T_bw`` of the right wing; the left hinge is its mirror image in y.
    axis_pitch_deg : float
        The body, head and hinges as given above, turned by this angle about the body y
        axis (positive raises the head): where the body frame's x axis lies in the
        animal's outline. 0 is the model's own axis; a track started from clicks sets it
        so that the clicked head-tail line is the body axis (see the tracker).
    """

    centerline: tuple = ((-1.25, 0.04), (-0.70, 0.02), (-0.15, -0.04), (0.35, -0.05),
                         (0.75, -0.02))
    body_radius: tuple = (0.0, 0.20, 0.36, 0.41, 0.38, 0.40, 0.36, 0.0)
    lateral_ratio: float = 1.2
    head_start: float = 0.62
    head_length: float = 0.63
    head_z: float = -0.04
    head_radius: tuple = (0.0, 0.24, 0.31, 0.29, 0.20, 0.0)
    wing_outline: tuple = field(default_factory=lambda: tuple(map(tuple, _default_wing_outline())))
    hinge: tuple = (0.30, 0.28, -0.27)
    axis_pitch_deg: float = 0.0

    def __post_init__(self):
        checks = {
            "centerline": (np.asarray(self.centerline, float), (5, 2)),
            "wing_outline": (np.asarray(self.wing_outline, float), (20, 2)),
            "hinge": (np.asarray(self.hinge, float), (3,)),
        }
        for name, (arr, shape) in checks.items():
            if arr.shape != shape:
                raise InputError(f"Expected FlyShape.{name} with shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise InputError(f"Expected finite FlyShape.{name}, got {arr.tolist()}")
        for name in ("body_radius", "head_radius"):
            arr = np.asarray(getattr(self, name), float)
            if arr.ndim != 1 or arr.size < 4 or np.any(arr < 0) or not np.all(np.isfinite(arr)):
                raise InputError(
                    f"Expected FlyShape.{name} at least 4 finite radii >= 0, got {arr.tolist()}"
                )
        cx = np.asarray(self.centerline, float)[:, 0]
        if np.any(np.diff(cx) <= 0):
            raise InputError(
                f"Expected FlyShape.centerline x increasing from tail to thorax, got {cx.tolist()}"
            )
        if self.head_length <= 0 or self.lateral_ratio <= 0:
            raise InputError(
                f"Expected positive head_length and lateral_ratio, got {self.head_length} and "
                f"{self.lateral_ratio}"
            )
        # store as tuples of floats so the dataclass stays hashable and comparable
        for name in ("centerline", "wing_outline"):
            object.__setattr__(
                self, name, tuple(tuple(float(v) for v in r) for r in getattr(self, name))
            )
        for name in ("body_radius", "head_radius", "hinge"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if not np.isfinite(self.axis_pitch_deg) or abs(self.axis_pitch_deg) > 45.0:
            raise InputError(
                f"Expected FlyShape.axis_pitch_deg finite and within 45 deg, got "
                f"{self.axis_pitch_deg!r}"
            )
        object.__setattr__(self, "axis_pitch_deg", float(self.axis_pitch_deg))

    def turn(self, points: np.ndarray) -> np.ndarray:
        """Points (..., 3) of the body's own geometry (centreline, head, hinge as given) in
        the body frame: turned by ``axis_pitch_deg`` about the y axis."""
        points = np.asarray(points, float)
        if self.axis_pitch_deg == 0.0:
            return points
        a = np.deg2rad(self.axis_pitch_deg)
        c, s = np.cos(a), np.sin(a)
        # R_y(a): x' = c x + s z, z' = -s x + c z; a point ahead of the origin rises (-z)
        Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        return points @ Ry.T

    # -- derived ------------------------------------------------------------------------
    @property
    def tail(self) -> np.ndarray:
        """Body-frame position of the abdomen tip."""
        x, z = self.centerline[0]
        return self.turn(np.array([x, 0.0, z]))

    @property
    def head_tip(self) -> np.ndarray:
        """Body-frame position of the front of the head."""
        return self.turn(np.array([self.head_start + self.head_length, 0.0, self.head_z]))

    @property
    def length(self) -> float:
        """Body length, head tip to abdomen tip (mm)."""
        return float(np.linalg.norm(self.head_tip - self.tail))

    @property
    def wing_length(self) -> float:
        """Hinge-to-tip span of the wing outline (mm)."""
        return float(np.asarray(self.wing_outline)[:, 1].max())

    def hinge_position(self, side: str) -> np.ndarray:
        """``T_bw`` of ``"left_wing"`` or ``"right_wing"`` in the body frame."""
        h = np.array(self.hinge)
        h[1] *= WING_SIDES[side]
        return self.turn(h)

    def wing_tip(self, side: str) -> np.ndarray:
        """Wing-frame position of the wing tip (the farthest point along the span)."""
        return np.array([0.0, WING_SIDES[side] * self.wing_length, 0.0])

    def scaled(self, factor: float) -> FlyShape:
        """The same shape with every length multiplied by ``factor``."""
        if not factor > 0:
            raise InputError(f"Expected a positive scale factor, got {factor!r}")
        f = float(factor)
        return replace(
            self,
            centerline=tuple((x * f, z * f) for x, z in self.centerline),
            body_radius=tuple(r * f for r in self.body_radius),
            head_start=self.head_start * f,
            head_length=self.head_length * f,
            head_z=self.head_z * f,
            head_radius=tuple(r * f for r in self.head_radius),
            wing_outline=tuple((x * f, y * f) for x, y in self.wing_outline),
            hinge=tuple(h * f for h in self.hinge),
        )

    def centered(self) -> FlyShape:
        """The same shape shifted along x (and z) so the head-tail midpoint is the origin."""
        upright = replace(self, axis_pitch_deg=0.0)  # shifted in its own geometry
        mid = 0.5 * (upright.head_tip + upright.tail)
        dx, dz = float(mid[0]), float(mid[2])
        return replace(
            self,
            centerline=tuple((x - dx, z - dz) for x, z in self.centerline),
            head_start=self.head_start - dx,
            head_z=self.head_z - dz,
            hinge=(self.hinge[0] - dx, self.hinge[1], self.hinge[2] - dz),
        )


# -- B-spline primitives -----------------------------------------------------------------------
def _clamped_spline(ctrl: np.ndarray, degree: int = 3) -> BSpline:
    ctrl = np.asarray(ctrl, dtype=float)
    n = len(ctrl)
    k = min(degree, n - 1)
    inner = np.linspace(0.0, 1.0, n - k + 1)
    t = np.concatenate([np.zeros(k), inner, np.ones(k)])
    return BSpline(t, ctrl, k)


def _ends_dense(n: int) -> np.ndarray:
    """n parameters over [0, 1], denser near the ends."""
    return 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, n))


@lru_cache(maxsize=64)
def _clamped_basis(n_ctrl: int, n: int, derivative: int = 0) -> np.ndarray:
    """(n, n_ctrl) values (or a derivative) of :func:`_clamped_spline`'s basis functions at
    :func:`_ends_dense` (n): a curve's samples are this times its control points. The
    same for every shape: cached, read-only."""
    spline = _clamped_spline(np.eye(n_ctrl))
    out = (spline.derivative(derivative) if derivative else spline)(_ends_dense(n))
    out.setflags(write=False)
    return out


def _periodic_spline(ctrl: np.ndarray, degree: int = 3) -> BSpline:
    """Closed uniform B-spline through the periodic control polygon, u in [0, 1)."""
    ctrl = np.asarray(ctrl, dtype=float)
    n = len(ctrl)
    c = np.concatenate([ctrl, ctrl[:degree]])
    t = (np.arange(n + 2 * degree + 1) - degree) / n
    return BSpline(t, c, degree, extrapolate="periodic")


@dataclass(frozen=True)
class PartGeometry:
    """Sampled surface of one model part in its own frame.

    ``rings`` (n_u, n_v, 3) are cross-sections (for a wing, n_u = 1 and the ring is the
    outline); ``points`` are all surface points (n_u * n_v, 3) and ``triangles`` index them.
    """

    name: str
    rings: np.ndarray
    points: np.ndarray
    triangles: np.ndarray
    closed_outline: bool


def _revolve(center: np.ndarray, tangent: np.ndarray, radius: np.ndarray, lateral: float,
             n_v: int) -> np.ndarray:
    """Rings (n_u, n_v, 3) of an elliptical tube about a centreline in the x-z plane."""
    tan = tangent / np.linalg.norm(tangent, axis=1, keepdims=True)
    # normal in the x-z plane, pointing down (+z) when the centreline runs along +x
    normal = np.column_stack([-tan[:, 2], np.zeros(len(tan)), tan[:, 0]])
    binormal = np.array([0.0, 1.0, 0.0])
    phi = np.linspace(0.0, 2.0 * np.pi, n_v, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    r = np.clip(radius, 0.0, None)[:, None, None]
    return center[:, None, :] + r * (
        c[None, :, None] * normal[:, None, :] + lateral * s[None, :, None] * binormal
    )


@lru_cache(maxsize=32)
def _tube_triangles(n_u: int, n_v: int) -> np.ndarray:
    """Triangles of a tube of n_u rings of n_v points (the same for every shape: cached,
    read-only)."""
    i, j = np.meshgrid(np.arange(n_u - 1), np.arange(n_v), indexing="ij")
    a = i * n_v + j
    b = i * n_v + (j + 1) % n_v
    c = (i + 1) * n_v + j
    d = (i + 1) * n_v + (j + 1) % n_v
    out = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    out.setflags(write=False)
    return out


def build_parts(shape: FlyShape, *, n_u: int = 24, n_v: int = 16,
                n_wing: int = 48, wings: bool = True) -> dict[str, PartGeometry]:
    """Sample every part of ``shape`` (local frames); body and head only if not ``wings``."""
    # body: C(u) in the x-z plane, R(u), u denser near the ends
    cl = np.asarray(shape.centerline)
    cxz = _clamped_basis(len(cl), n_u) @ cl
    dxz = _clamped_basis(len(cl), n_u, 1) @ cl
    center = np.column_stack([cxz[:, 0], np.zeros(n_u), cxz[:, 1]])
    tangent = np.column_stack([dxz[:, 0], np.zeros(n_u), dxz[:, 1]])
    radius = _clamped_basis(len(shape.body_radius), n_u) @ np.asarray(shape.body_radius)
    body = _revolve(center, tangent, radius, shape.lateral_ratio, n_v)
    # head: about the x axis
    n_h = max(n_u // 2, 6)
    hu = _ends_dense(n_h)
    hcenter = np.column_stack(
        [shape.head_start + shape.head_length * hu, np.zeros_like(hu),
         np.full_like(hu, shape.head_z)]
    )
    htan = np.tile([1.0, 0.0, 0.0], (len(hu), 1))
    hradius = _clamped_basis(len(shape.head_radius), n_h) @ np.asarray(shape.head_radius)
    head = _revolve(hcenter, htan, hradius, shape.lateral_ratio, n_v)
    body, head = shape.turn(body), shape.turn(head)
    parts = {}
    for name, rings in (("body", body), ("head", head)):
        parts[name] = PartGeometry(
            name, rings, rings.reshape(-1, 3), _tube_triangles(*rings.shape[:2]), False
        )
    if not wings:
        return parts
    # wings: closed planar outline, span along +y (right) or -y (left), in the z = 0 plane
    outline = _periodic_spline(np.asarray(shape.wing_outline))(
        np.linspace(0.0, 1.0, n_wing, endpoint=False)
    )
    for side, sign in WING_SIDES.items():
        pts = np.column_stack([outline[:, 0], sign * outline[:, 1], np.zeros(n_wing)])
        centre = pts.mean(axis=0)
        allpts = np.vstack([pts, centre])
        k = np.arange(n_wing)
        tris = np.column_stack([np.full(n_wing, n_wing), k, (k + 1) % n_wing])
        parts[side] = PartGeometry(side, pts[None], allpts, tris, True)
    return parts


class FlyModel:
    """A fly shape sampled once, with the kinematic chain of Eqs. 5-6.

    Parameters
    ----------
    shape : FlyShape
    n_u, n_v : int
        Rings along the body and points around each ring.
    n_wing : int
        Points on each wing outline.
    wings : bool
        False for a model of the body and head alone (what fitting the body's shape
        renders thousands of times).
    """

    def __init__(self, shape: FlyShape | None = None, *, n_u: int = 24, n_v: int = 16,
                 n_wing: int = 48, wings: bool = True):
        self.shape = shape if shape is not None else FlyShape()
        self.parts = build_parts(self.shape, n_u=n_u, n_v=n_v, n_wing=n_wing, wings=wings)
        self.hinges = {s: self.shape.hinge_position(s) for s in WING_SIDES}

    @cached_property
    def all_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Every part's points stacked (P, 3) in local frames and the part index (P,)."""
        pts = [self.parts[p].points for p in PARTS]
        idx = np.concatenate([np.full(len(q), i) for i, q in enumerate(pts)])
        return np.vstack(pts), idx

    def derived(self, what, make):
        """``make()``, made once per model and kept under ``what``: what registration and
        the constraints derive from the model's fixed geometry, asked for every frame."""
        cache = self.__dict__.setdefault("_derived", {})
        if what not in cache:
            cache[what] = make()
        return cache[what]

    def transform(self, pose, part: str, points_local: np.ndarray) -> np.ndarray:
        """Map part-frame points (P, 3) to world points (..., P, 3) for poses (..., 15).

        Eq. 5: ``X' = Rb (Rw X + T_bw) + T`` for a wing, ``X' = Rb X + T`` for body/head.
        """
        T, qb, qlw, qrw = split_state(pose)
        Rb = rotation_matrices(qb)
        X = np.asarray(points_local, dtype=float)
        if part in WING_SIDES:
            Rw = rotation_matrices(qlw if part == "left_wing" else qrw)
            X = X @ np.swapaxes(Rw, -1, -2) + self.hinges[part]
            Xb = X @ np.swapaxes(Rb, -1, -2)
        elif part in ("body", "head"):
            Xb = X @ np.swapaxes(Rb, -1, -2)
        else:
            raise InputError(f"Expected part one of {PARTS}, got {part!r}")
        return Xb + T[..., None, :]

    def world_points(self, pose) -> dict[str, np.ndarray]:
        """Every part's surface points in the world for poses (..., 15): part -> (..., P, 3)."""
        return {p: self.transform(pose, p, self.parts[p].points) for p in PARTS}

    def world_rings(self, pose, part: str) -> np.ndarray:
        """A part's rings (n_u, n_v, 3) in the world for one pose (15,)."""
        g = self.parts[part]
        n_u, n_v = g.rings.shape[:2]
        return self.transform(pose, part, g.rings.reshape(-1, 3)).reshape(n_u, n_v, 3)

    def landmarks(self, pose) -> dict[str, np.ndarray]:
        """World positions of the six initialization points for poses (..., 15)."""
        s = self.shape
        out = {
            "head": self.transform(pose, "body", s.head_tip[None])[..., 0, :],
            "tail": self.transform(pose, "body", s.tail[None])[..., 0, :],
        }
        for side, prefix in (("left_wing", "left"), ("right_wing", "right")):
            out[f"{prefix}_hinge"] = self.transform(pose, side, np.zeros((1, 3)))[..., 0, :]
            out[f"{prefix}_tip"] = self.transform(pose, side, s.wing_tip(side)[None])[..., 0, :]
        return out


LANDMARKS = ("head", "tail", "left_hinge", "left_tip", "right_hinge", "right_tip")
