"""Automatic initialization: the first frame's pose and shape from the masks alone (past
the paper).

1. Body centre and axis: in every view the body mask's centroid and principal axis (image
   moments of its largest blob). The centroids' rays meet near the body's centre
   (least-squares triangulation); each view's axis line and its camera centre span a
   plane that holds the 3D axis, so the axis is the direction most orthogonal to all the
   planes' normals (the smallest singular vector, views weighted by how elongated the body
   looks in them). The body length comes from the views' apparent lengths.
2. The body's shape (length, width profile, head) is fitted to the body masks once for
   each way the axis may point: the body's silhouettes hardly tell roll or head from tail,
   but a shape fitted the wrong way round fits the wings' evidence worse. The fitted body
   is then grown by the median offset of registration's body edges (about 0.6 px): the
   body masks lose the animal's blended outline pixels to the appendages, and a body
   thinner than the edges that registration finds makes it pull the pose off the animal.
3. What silhouettes cannot tell directly (head or tail first, roll, upside down) is
   resolved by hypotheses: both directions of the axis times ``rolls`` rolls about it.
   For each, both wings are placed on a grid of stroke positions, deviations and
   rotations about the span, chosen in turn against each other by the whole model's
   silhouette overlap with the foreground; a wing pose whose blade passes through the body
   is not the animal's and is never tried. Hypotheses are ranked by that overlap.
4. The best ``keep_bodies``: each gets its own wings' size (one factor, fitted to the
   foreground), its wings placed again on a finer grid, and a short fit by filter updates
   (registration); a fit that takes a wing through the body has its wings placed again
   where it put the body. The one whose silhouettes overlap the foreground most wins.
5. The winner's body shape is fitted again at its pose (and grown to the edges), its
   wings' size too, and the pose refined with the roll constraint on. A runner-up
   (step 6) whose refined body is the winner's goes no further. The rotation of a wing
   about its span is the least determined angle (a wing held over the back is half hidden
   by the body), so the fit is restarted with each wing mirrored onto the other side and
   with each wing, and both, turned by +-``hop_deg``; a mirror-image pair is preferred
   unless a free pair overlaps the foreground clearly better (``symmetric_margin``), as a
   fly holds its wings about symmetrically at rest and in flight.
6. When another body hypothesis came close (within ``ambiguity_margin`` of the winner's
   overlap, and more than ``distinct_body_deg`` from its body) it is finished the same
   way; if the two then still fit about equally well (within ``tie_margin``), the start is
   ambiguous and reported.
7. The result is judged: a silhouette overlap below ``min_iou``, a mean edge residual above
   ``max_residual_px`` (or ``max_residual_bl`` of the body's length in pixels, where that
   is more) or a wing mostly off the foreground is a failure, reported with its numbers,
   never a silent start.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .camera import triangulate
from .errors import RecordingError
from .filter import FilterConfig, mean_residual_px, update
from .init import registration_model
from .kernels import polygon_spans
from .kinematics import wing_angles, wing_quaternion
from .model import WING_SLICES, FlyModel, FlyShape, body_turn_deg, make_state, rotation_matrices
from .recover import check_wings, mean_iou, part_masks, silhouette_iou
from .register import register
from .render import fill_projected
from .shape_fit import fit_body_shape, fit_wing_scale, match_body_to_edges

__all__ = ["AutoInitConfig", "AutoInitResult", "auto_initialize", "body_axis"]

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class AutoInitConfig:
    """Options of the automatic initialization (the steps are the module's)."""

    # 2-3: body hypotheses, and the body's shape fitted for each way the axis may point
    rolls: int = 12
    fit_shape: bool = True  # body shape and wings' size fitted (else the default, scaled)
    # the given shape as it is, not scaled to the masks' length (finding a tracked fly again)
    keep_scale: bool = False
    direction_evaluations: int = 60
    # the wings placed on each: a grid over stroke position (-max..max), deviation and
    # rotation about the span (``rotations`` equal steps over 0-180 deg), scored where the
    # fly's reach is ``placement_px`` pixels across, chosen in turn for ``placement_rounds``
    strokes: int = 13
    max_stroke_deg: float = 95.0
    deviations_deg: tuple = (-20.0, 0.0, 20.0)
    rotations: int = 6
    placement_rounds: int = 3
    placement_px: float = 40.0
    # what the animal cannot do: a blade inside the body (fraction of it), or a wing turned
    # over (rotation about the span outside -out..180+out deg)
    max_inside: float = 0.02
    max_rotation_out_deg: float = 30.0
    # 4: the best few, each with its wings placed again on a finer grid, then polished (a
    # local grid about the pose, at full resolution up to ``polish_px``) and fitted
    keep_bodies: int = 4
    fine_rotations: int = 9
    fine_placement_px: float = 80.0
    polish: int = 1
    local_stroke_deg: tuple = (-8.0, 0.0, 8.0)
    local_deviation_deg: tuple = (-8.0, 0.0, 8.0)
    local_rotation_deg: tuple = (-30.0, -15.0, 0.0, 15.0, 30.0)
    polish_px: float = 240.0
    refine_iterations: int = 6
    # 5: the winner finished: its body shape refitted, a longer fit, restarts
    refit_body: bool = True
    max_grow_px: float = 2.0  # the refitted body grown to registration's edges, at most
    shape_evaluations: int = 150
    final_iterations: int = 12
    roll_constraint: bool = True  # in the winner's fits (the paper's Appendix)
    restart_iterations: int = 6
    restart_rounds: int = 2
    restart_fits: int = 4  # of the starts, the best this many (as they are) also fitted
    hop_deg: float = 35.0
    # the overlap a pair of wings that are not mirror images (some angle more than
    # ``symmetric_deg`` apart) must gain over a pair that are
    symmetric_margin: float = 0.02
    symmetric_deg: float = 15.0
    # 6: a runner-up whose body is more than ``distinct_body_deg`` from the winner's and
    # whose overlap is within ``ambiguity_margin`` of the winner's finished one is finished
    # too; closer than ``tie_margin`` after that, the start is reported as ambiguous
    distinct_body_deg: float = 30.0
    ambiguity_margin: float = 0.06
    tie_margin: float = 0.01
    # 7: the result's judgement. On 180 synthetic development flies (3 views, the fly about
    # 80 px long) the right starts overlapped 0.76-0.91 with residuals up to 1.6 px; a
    # smaller image of the fly overlaps less (its outline is a larger part of it)
    min_iou: float = 0.75
    # the edges' mean residual: at most this many pixels, or this fraction of the body's
    # length in the views where that is more (a shape's misfit is a fraction of the animal,
    # so its pixels grow with the image scale)
    max_residual_px: float = 1.75
    max_residual_bl: float = 0.02
    min_wing_precision: float = 0.7


@dataclass
class AutoInitResult:
    state: np.ndarray
    shape: FlyShape
    iou: float
    residual_px: float
    wing_precision: dict


def _blob_moments(mask: np.ndarray):
    """Centroid (2,), unit principal axis (2,), elongation and length (px) of the largest
    blob of a bool mask; None without one."""
    m = mask.astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    ys, xs = np.nonzero(lab == k)
    if len(xs) < 10:
        return None
    pts = np.column_stack([xs, ys]).astype(float)
    c = pts.mean(0)
    cov = np.cov((pts - c).T)
    w, v = np.linalg.eigh(cov)
    axis = v[:, 1]
    proj = (pts - c) @ axis
    length = float(proj.max() - proj.min() + 1.0)
    return c, axis, float(np.sqrt(w[1] / max(w[0], 1e-9))), length


def body_axis(cameras, targets) -> tuple[np.ndarray, np.ndarray, float]:
    """World centre (3,), unit axis (3,) (either sign) and length (mm) of the body."""
    cents, normals, weights, lengths = [], [], [], []
    for cam, t in zip(cameras, targets, strict=True):
        mom = None if t is None else _blob_moments(t.body > 0.5)
        if mom is None:
            cents.append(np.full(2, np.nan))
            continue
        c, a, elong, length = mom
        c_img = c + t.box[:2]
        cents.append(c_img)
        n0, _ = cam.rays(c_img)
        n1, _ = cam.rays(c_img + 10.0 * a)
        nrm = np.cross(n0, n1)
        nrm /= np.linalg.norm(nrm)
        normals.append(nrm)
        weights.append(min(elong - 1.0, 3.0))
        lengths.append((cam, length))
    if len(normals) < 2:
        raise RecordingError("automatic initialization: the fly's body is seen in fewer than "
                             "two views of the first frame")
    X, _ = triangulate(cameras, np.array(cents)[:, None, :])
    centre = X[0]
    if not np.all(np.isfinite(centre)):
        raise RecordingError("automatic initialization: the body's views do not meet")
    Nm = np.array(normals) * np.maximum(np.array(weights), 1e-3)[:, None]
    axis = np.linalg.svd(Nm)[2][-1]
    # the length: each view's apparent length over the axis' foreshortening in it
    est = []
    for cam, length in lengths:
        p0, p1 = cam.project(centre - axis), cam.project(centre + axis)
        px_per_mm = np.linalg.norm(p1 - p0) / 2.0
        if px_per_mm > 1e-6:
            est.append((px_per_mm, length / px_per_mm))
    est.sort(reverse=True)  # the view that sees the axis least foreshortened is best
    length = float(est[0][1]) if est else 2.5
    return centre, axis, length


def _body_frames(axis: np.ndarray, n_rolls: int) -> np.ndarray:
    """Body rotations (2 * n_rolls, 3, 3): x along +-axis, every roll about it."""
    out = []
    for sign in (1.0, -1.0):
        x = sign * axis / np.linalg.norm(axis)
        ref = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        y0 = np.cross(ref, x)
        y0 /= np.linalg.norm(y0)
        for r in np.linspace(0.0, 2 * np.pi, n_rolls, endpoint=False):
            y = Rotation.from_rotvec(r * x).apply(y0)
            out.append(np.column_stack([x, y, np.cross(x, y)]))
    return np.array(out)


def _angle_grid(side: str, theta, phi, psi) -> np.ndarray:
    """Wing -> body quaternions (H, 4) of every combination of stroke position, deviation
    and rotation about the span (rad)."""
    T, F, S = np.meshgrid(theta, phi, psi, indexing="ij")
    return wing_quaternion(T.ravel(), F.ravel(), S.ravel(), side)


def _global_quats(cfg: AutoInitConfig, rotations: int) -> dict:
    """The wings anywhere: strokes over +-``max_stroke_deg``, ``rotations`` rotations in
    equal steps over 0-180 deg."""
    return {s: _angle_grid(s, np.deg2rad(np.linspace(-cfg.max_stroke_deg, cfg.max_stroke_deg,
                                                      cfg.strokes)),
                           np.deg2rad(np.asarray(cfg.deviations_deg, float)),
                           np.deg2rad(np.arange(rotations) * 180.0 / rotations))
            for s in WING_SLICES}


def _local_quats(x: np.ndarray, cfg: AutoInitConfig) -> dict:
    """Each wing near where it is in x: its angles plus the ``local_*_deg`` offsets (its
    current rotation first)."""
    d = [np.deg2rad(np.asarray(v, float)) for v in (cfg.local_stroke_deg,
                                                      cfg.local_deviation_deg,
                                                      cfg.local_rotation_deg)]
    out = {}
    for s, sl in WING_SLICES.items():
        theta, phi, psi = wing_angles(x[sl], s)
        out[s] = np.concatenate([x[None, sl], _angle_grid(s, theta + d[0], phi + d[1],
                                                          psi + d[2])])
    return out


def _wing_samples(model: FlyModel, side: str) -> np.ndarray:
    """Points (P, 3) over a wing's blade in its frame, away from the hinge: the outline
    shrunk towards its centroid in steps (the wing is planar; its outline alone would miss
    a blade through the body), without the third of the span nearest the hinge (which sits
    on the thorax, and inside a body fitted a little wider than the model's)."""
    ring = model.parts[side].rings[0]
    c = ring.mean(axis=0)
    pts = np.concatenate([c + k * (ring - c) for k in (0.0, 0.35, 0.7, 1.0)])
    span = np.abs(pts[:, 1])
    return pts[span > span.max() / 3.0]


def wing_inside_body(model: FlyModel, q_wing: np.ndarray, side: str, *,
                     shrink: float = 0.85) -> np.ndarray:
    """Fraction (H,) of wing ``side``'s blade inside the body at each wing -> body
    quaternion (H, 4).

    A wing cannot pass through the body: a pose with its blade inside is not the animal.
    The body is taken as its rings' elliptical cross-sections, ``shrink`` times their size
    (a wing folded against the body may touch it)."""
    rings = model.parts["body"].rings  # (n_u, n_v, 3) in the body frame
    c = rings.mean(axis=1)
    order = np.argsort(c[:, 0])
    xs, cz = c[order, 0], c[order, 2]
    a = np.abs(rings[..., 1] - c[:, None, 1]).max(axis=1)[order] * shrink
    b = np.abs(rings[..., 2] - c[:, None, 2]).max(axis=1)[order] * shrink
    Rw = rotation_matrices(q_wing)  # (H, 3, 3)
    pb = _wing_samples(model, side) @ np.swapaxes(Rw, -1, -2) + model.hinges[side]  # (H, P, 3)
    px = pb[..., 0]
    aa = np.interp(px, xs, a, left=0.0, right=0.0)
    bb = np.interp(px, xs, b, left=0.0, right=0.0)
    z = pb[..., 2] - np.interp(px, xs, cz)
    inside = (aa > 0) & (bb > 0) & (pb[..., 1] ** 2 * bb ** 2 + z ** 2 * aa ** 2
                                     < (aa * bb) ** 2)
    return inside.mean(axis=1)


def _leading_edge_up(q: np.ndarray, side: str, out_deg: float) -> np.ndarray:
    """Whether each wing rotation (..., 4) has its leading edge on the dorsal side of the
    stroke plane (the rotation about the span within -out..180+out deg). A flapping wing's
    leading edge leads, tilted up on the downstroke and on the upstroke alike, so it stays
    there; a wing turned over (the ventral surface up) is not a pose the animal takes."""
    psi = np.rad2deg(wing_angles(q, side)[..., 2])
    return (psi >= -out_deg) | (psi <= -180.0 + out_deg)


def _plausible(model: FlyModel, x: np.ndarray, cfg: AutoInitConfig) -> bool:
    """Whether both wings of state x are as the animal can hold them: the blade out of the
    body and the leading edge up."""
    return all(bool(_leading_edge_up(x[sl], s, cfg.max_rotation_out_deg))
               and float(wing_inside_body(model, x[None, sl], s)[0]) <= cfg.max_inside
               for s, sl in WING_SLICES.items())


class _Grid:
    """Wing poses to try, per side: quaternions (H, 4), the outlines in the body frame
    (H, n, 3) and which poses keep the blade out of the body (at least one per side)."""

    def __init__(self, model: FlyModel, quats: dict, cfg: AutoInitConfig):
        self.q, self.outline, self.allowed = quats, {}, {}
        for s, q in quats.items():
            Rw = rotation_matrices(q)
            self.outline[s] = (model.parts[s].rings[0] @ np.swapaxes(Rw, -1, -2)
                               + model.hinges[s])
            inside = wing_inside_body(model, q, s)
            ok = (inside <= cfg.max_inside) & _leading_edge_up(q, s, cfg.max_rotation_out_deg)
            if not ok.any():  # the least bad rather than none
                ok[int(np.argmin(inside))] = True
            self.allowed[s] = ok


def _downsample(mask: np.ndarray, f: int) -> np.ndarray:
    """A bool mask at 1/f resolution (a pixel set where over half of its block is)."""
    if f == 1:
        return mask
    h, w = mask.shape
    pad = np.zeros((-(-h // f) * f, -(-w // f) * f), np.float32)
    pad[:h, :w] = mask
    return cv2.resize(pad, (pad.shape[1] // f, pad.shape[0] // f),
                      interpolation=cv2.INTER_AREA) > 0.5


class _View:
    """One camera's part of a wing placement: the fly's region (every hypothesis' reach)
    at a reduced resolution, its foreground, the body's silhouette and every wing
    hypothesis' silhouette as row spans (:func:`~flytrack.kernels.polygon_spans`)."""

    def __init__(self, coarse: FlyModel, x: np.ndarray, grid: _Grid, cam, t, placement_px):
        # body frame -> camera frame in one product
        M = cam.R @ rotation_matrices(x[3:7])
        c = cam.R @ x[:3] + cam.t
        outlines = {s: cam.project_camera(o @ M.T + c) for s, o in grid.outline.items()}
        body_px = [cam.project(coarse.world_rings(x, p)) for p in ("body", "head")]
        ext = [a.reshape(-1, 2) for a in (*outlines.values(), *body_px)]
        lo = np.fmin.reduce([np.fmin.reduce(a, axis=0) for a in ext], axis=0)  # NaN ignored
        hi = np.fmax.reduce([np.fmax.reduce(a, axis=0) for a in ext], axis=0)
        X0, Y0, X1, Y1 = t.box
        if not np.all(np.isfinite(np.r_[lo, hi])):  # nothing projects: the whole box
            lo, hi = np.array([X0, Y0], float), np.array([X1, Y1], float)
        x0 = int(np.clip(np.floor(lo[0]) - 2, X0, X1))
        y0 = int(np.clip(np.floor(lo[1]) - 2, Y0, Y1))
        x1 = int(np.clip(np.ceil(hi[0]) + 3, x0, X1))
        y1 = int(np.clip(np.ceil(hi[1]) + 3, y0, Y1))
        f = max(1, int(round(max(x1 - x0, y1 - y0) / placement_px)))
        crop = (x0, y0, x1, y1)
        body = np.zeros((y1 - y0, x1 - x0), np.uint8)
        for r in body_px:
            if np.all(np.isfinite(r)):
                fill_projected(r, body, crop)
        fg = t.fg > 0.5
        inner = fg[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0]
        self.body = _downsample(body > 0, f)
        self.fg = _downsample(inner, f)
        # the foreground outside the fly's reach: in every union, at this resolution
        self.fg_outside = (np.count_nonzero(fg) - np.count_nonzero(inner)) / f ** 2
        self.spans = {}
        for s, o in outlines.items():
            starts, spans = polygon_spans(np.ascontiguousarray((o - (x0, y0) + 0.5) / f - 0.5),
                                          *self.fg.shape)
            self.spans[s] = (starts, np.repeat(np.arange(len(starts) - 1), np.diff(starts)),
                             spans)

    def mask(self, side: str, k: int) -> np.ndarray:
        """The silhouette (bool, the view's reduced size) of ``side``'s hypothesis k."""
        starts, _, spans = self.spans[side]
        r, c0, c1 = spans[starts[k]:starts[k + 1]].T
        edges = np.zeros((self.fg.shape[0], self.fg.shape[1] + 1), np.int32)
        np.add.at(edges, (r, c0), 1)
        np.add.at(edges, (r, c1), -1)
        return np.cumsum(edges, axis=1)[:, :-1] > 0

    def iou(self, side: str, covered: np.ndarray) -> np.ndarray:
        """IoU with the foreground of (covered | wing) for every hypothesis of ``side``."""
        starts, k, spans = self.spans[side]
        free = ~covered
        gain = []  # per hypothesis: new pixels on and off the foreground
        for img in (self.fg & free, ~self.fg & free):
            c = np.zeros((img.shape[0], img.shape[1] + 1), np.int32)
            np.cumsum(img, axis=1, out=c[:, 1:])
            gain.append(np.bincount(k, c[spans[:, 0], spans[:, 2]] - c[spans[:, 0], spans[:, 1]],
                                    minlength=len(starts) - 1))
        inter = np.count_nonzero(covered & self.fg) + gain[0]
        union = np.count_nonzero(covered | self.fg) + self.fg_outside + gain[1]
        return inter / np.maximum(union, 1.0)


def _place_wings(coarse: FlyModel, x: np.ndarray, cameras, targets, grid: _Grid,
                 cfg: AutoInitConfig, placement_px: float) -> tuple[np.ndarray, float]:
    """x with both wings where the whole model's silhouettes overlap the foreground best,
    and that overlap (the views' mean IoU, at the placement's resolution).

    Each wing tries every pose of the grid that keeps its blade out of the body
    (:func:`wing_inside_body`); the two are chosen in turn, each against the other's
    choice, until neither changes. The score is the model's silhouette IoU with the
    foreground, so a wing hidden behind the body costs nothing and one off the fly costs
    what it covers. Views are scored at a resolution where the fly's reach is about
    ``placement_px`` pixels across.
    """
    views = [_View(coarse, x, grid, cam, t, placement_px)
             for cam, t in zip(cameras, targets, strict=True) if t is not None]
    choice = {"left_wing": -1, "right_wing": -1}  # -1: not placed yet
    score = 0.0
    for _ in range(cfg.placement_rounds):
        before = dict(choice)
        for side, other in (("left_wing", "right_wing"), ("right_wing", "left_wing")):
            total = np.zeros(len(grid.q[side]))
            for v in views:
                covered = v.body.copy()
                if choice[other] >= 0:
                    covered |= v.mask(other, choice[other])
                total += v.iou(side, covered)
            total[~grid.allowed[side]] = -np.inf
            choice[side] = int(np.argmax(total))
            score = float(total[choice[side]]) / max(len(views), 1)
        if choice == before:
            break
    out = x.copy()
    for side, sl in WING_SLICES.items():
        out[sl] = grid.q[side][choice[side]]
    return out, score


def _polish(coarse: FlyModel, x: np.ndarray, cameras, targets, cfg: AutoInitConfig
            ) -> np.ndarray:
    """x with its wings moved to the best of the poses near them (full resolution)."""
    grid = _Grid(coarse, _local_quats(x, cfg), cfg)
    return _place_wings(coarse, x, cameras, targets, grid, cfg, cfg.polish_px)[0]


def _symmetric(x: np.ndarray, max_deg: float) -> bool:
    """Whether the two wings are mirror images (stroke position, deviation and rotation
    each within ``max_deg``)."""
    left, right = (wing_angles(x[WING_SLICES[s]], s) for s in ("left_wing", "right_wing"))
    d = left - right
    d = (d + np.pi) % (2 * np.pi) - np.pi
    return bool(np.all(np.abs(d) <= np.deg2rad(max_deg)))


def _models(shape: FlyShape) -> tuple[FlyModel, FlyModel]:
    """The coarse model hypotheses are placed with, and the one registration refines."""
    return FlyModel(shape, n_u=16, n_v=12, n_wing=24), registration_model(shape)


@dataclass
class _Unfitted:
    """A restart's start kept as it was (what a fit result offers the search)."""

    x: np.ndarray
    residual_px: float


class _Search:
    """The frame's views and the fits that every stage of the search shares."""

    def __init__(self, cameras, targets, cfg: AutoInitConfig, fcfg: FilterConfig,
                 register_cfg):
        self.cameras, self.targets, self.cfg, self.register_cfg = cameras, targets, cfg, \
            register_cfg
        self.fcfg = fcfg
        self.final = replace(fcfg, iterations=cfg.final_iterations,
                             roll_constraint=cfg.roll_constraint)
        self.P0 = np.diag(np.r_[np.full(3, 0.1), np.full(4, 0.1), np.full(8, 0.3)] ** 2)
        self._grids = {}  # (shape, rotations) -> (coarse model, _Grid)

    def fit(self, model: FlyModel, x: np.ndarray, fcfg: FilterConfig):
        return update(model, x, self.P0, lambda y: register(model, y, self.cameras,
                                                             self.targets, self.register_cfg),
                      fcfg)

    def residual(self, model: FlyModel, x: np.ndarray) -> float:
        """Mean edge residual (px) of state x, as a fit reports it."""
        return mean_residual_px(model, x, register(model, x, self.cameras, self.targets,
                                                   self.register_cfg))

    def edge_matched(self, shape: FlyShape, x: np.ndarray) -> FlyShape:
        """:func:`~flytrack.shape_fit.match_body_to_edges` at x."""
        shape, px = match_body_to_edges(shape, x, self.cameras, self.targets,
                                        register_cfg=self.register_cfg,
                                        max_px=self.cfg.max_grow_px)
        log.debug("body edges %.2f px outside the shape", px,
                  extra={"state": x, "stage": "edges"})
        return shape

    def judge(self, model: FlyModel, x: np.ndarray):
        """Silhouette overlap with the foreground, and how well each wing lies on it."""
        masks = part_masks(model, x, self.cameras, self.targets)
        return (mean_iou(silhouette_iou(masks, self.targets)),
                check_wings(masks, self.targets).precision)

    def place(self, shape: FlyShape, x: np.ndarray, rotations: int, placement_px: float):
        """x with its wings placed on the global grid of ``rotations`` rotations."""
        key = (shape, rotations)
        if key not in self._grids:  # the grid is in the body frame: one per shape
            coarse = FlyModel(shape, n_u=16, n_v=12, n_wing=16)
            self._grids[key] = coarse, _Grid(coarse, _global_quats(self.cfg, rotations),
                                             self.cfg)
        coarse, grid = self._grids[key]
        return _place_wings(coarse, x, self.cameras, self.targets, grid, self.cfg,
                            placement_px)

    def candidate(self, shape: FlyShape, x: np.ndarray):
        """A ranked body hypothesis refined: (overlap, fit, shape)."""
        cfg = self.cfg
        if cfg.fit_shape:  # the wings' size where they were placed, then placed again
            shape = fit_wing_scale(shape, x, self.cameras, self.targets).shape
            x, _ = self.place(shape, x, cfg.fine_rotations, cfg.fine_placement_px)
        coarse, model = _models(shape)
        for _ in range(cfg.polish):
            x = _polish(coarse, x, self.cameras, self.targets, cfg)
        fit = self.fit(model, x, self.fcfg)
        if not _plausible(coarse, fit.x, cfg):
            # the fit took a wing through the body or turned it over: both placed again
            # where the fit put the body, and fitted again (or kept as placed)
            y, _ = self.place(shape, fit.x, cfg.fine_rotations, cfg.fine_placement_px)
            y = _polish(coarse, y, self.cameras, self.targets, cfg)
            fit = self.fit(model, y, self.fcfg)
            if not _plausible(coarse, fit.x, cfg):
                fit = _Unfitted(y, self.residual(model, y))
        iou, prec = self.judge(model, fit.x)
        if not _plausible(coarse, fit.x, cfg):
            iou = 0.0  # a wing through the body or turned over: not the animal
        log.debug("hypothesis: overlap %.3f, wings on the foreground %.2f, residual %.2f px",
                  iou, np.nanmean(list(prec.values())), fit.residual_px,
                  extra={"state": fit.x, "stage": "hypothesis"})
        return iou, fit, shape

    def restart(self, model: FlyModel, coarse: FlyModel, fit, iou: float, prec: dict):
        """The fit, or a better one from the starts of :func:`_restarts`: each judged as it
        is, and the ``restart_fits`` best of them fitted too (registration may drift off a
        better overlap, and a start may need the fit to come into it); mirror-image pairs
        of wings preferred by ``symmetric_margin``. Rounds until no start is better."""
        cfg = self.cfg
        restart = replace(self.final, iterations=cfg.restart_iterations)

        def scored(name, y, m):
            i_m, p_m = self.judge(model, y)
            log.debug("%s%s: overlap %.3f", name, ", fitted" if m else "", i_m,
                      extra={"state": y, "stage": "restart"})
            score = i_m + cfg.symmetric_margin * _symmetric(y, cfg.symmetric_deg)
            return (score if _plausible(coarse, y, cfg) else -np.inf), i_m, p_m, y, m, name

        for _ in range(cfg.restart_rounds):
            best = iou + cfg.symmetric_margin * _symmetric(fit.x, cfg.symmetric_deg)
            if not _plausible(coarse, fit.x, cfg):
                best = -np.inf  # any start that leaves the wings as the animal holds them
            tried = [scored(name, x, None) for name, x in _restarts(fit.x, cfg.hop_deg)]
            for _, _, _, x, _, name in sorted(tried, key=lambda t: -t[0])[: cfg.restart_fits]:
                fitted = self.fit(model, x, restart)
                tried.append(scored(name, fitted.x, fitted))
            top = max(tried, key=lambda t: t[0])
            if not top[0] > best:
                break
            _, iou, prec, y, m, _ = top
            fit = m if m is not None else _Unfitted(y, self.residual(model, y))
        return iou, prec, fit

    def mirrored(self, model: FlyModel, coarse: FlyModel, x: np.ndarray) -> np.ndarray:
        """x, or x with one wing mirrored onto the other side where that overlaps the
        foreground better, judged as they are: before a fit with the roll constraint, which
        would turn the body to make a misplaced wing's pair symmetric."""
        cfg = self.cfg
        best, out = -np.inf, x
        for name, y in [("as placed", x), *_mirrored(x)]:
            if not _plausible(coarse, y, cfg):
                continue
            iou, _ = self.judge(model, y)
            log.debug("before the fit, %s: overlap %.3f", name, iou,
                      extra={"state": y, "stage": "mirrored"})
            if iou > best:
                best, out = iou, y
        return out

    def finish(self, fit, shape: FlyShape, winner: np.ndarray | None = None):
        """The winner's shape refitted, its pose refined and restarted (module, step 5):
        (overlap, wing precision, fit, shape). For a runner-up (``winner``, the winner's
        finished state), None when its refined body is the winner's (within
        ``distinct_body_deg``): the winner's restarts have covered that pose."""
        cfg = self.cfg
        if cfg.fit_shape and cfg.refit_body:
            shape = fit_body_shape(shape, fit.x, self.cameras, self.targets, fit_length=True,
                                   max_evaluations=cfg.shape_evaluations).shape
            shape = self.edge_matched(shape, fit.x)
        if cfg.fit_shape:
            shape = fit_wing_scale(shape, fit.x, self.cameras, self.targets).shape
        coarse, model = _models(shape)
        x = self.mirrored(model, coarse,
                          _polish(coarse, fit.x, self.cameras, self.targets, cfg))
        fit = self.fit(model, x, self.final)
        iou, prec = self.judge(model, fit.x)
        log.debug("refined: overlap %.3f, residual %.2f px", iou, fit.residual_px,
                  extra={"state": fit.x, "stage": "refined"})
        if winner is not None and body_turn_deg(fit.x, winner) <= cfg.distinct_body_deg:
            return None
        iou, prec, fit = self.restart(model, coarse, fit, iou, prec)
        return iou, prec, fit, shape


def _mirrored(x: np.ndarray) -> list:
    """Named starts: x with each wing mirrored onto the other side."""
    out = []
    for src, dst in (("left_wing", "right_wing"), ("right_wing", "left_wing")):
        y = x.copy()
        y[WING_SLICES[dst]] = wing_quaternion(*wing_angles(x[WING_SLICES[src]], src), dst)
        out.append((f"{src} mirrored", y))
    return out


def _restarts(x: np.ndarray, hop_deg: float) -> list:
    """Named starts near x: each wing mirrored onto the other side (:func:`_mirrored`), each
    wing and both turned about their spans by -hop and +hop."""
    out = _mirrored(x)
    for hop in (-hop_deg, hop_deg):
        for sides in (("left_wing",), ("right_wing",), ("left_wing", "right_wing")):
            y = x.copy()
            for side in sides:
                theta, phi, psi = wing_angles(x[WING_SLICES[side]], side)
                y[WING_SLICES[side]] = wing_quaternion(theta, phi, psi + np.deg2rad(hop), side)
            out.append((f"{' and '.join(sides)} turned {hop:+.0f} deg", y))
    return out


def _length_px(shape: FlyShape, x: np.ndarray, cameras) -> float:
    """The body's length in pixels where it is, seen side on (mean over the views)."""
    px = [shape.length / float(cam.mm_per_px(x[:3])) for cam in cameras
          if float(cam.depth(x[:3])) > 0]
    return float(np.mean(px)) if px else 0.0


def auto_initialize(cameras, targets, shape: FlyShape | None = None, *,
                    cfg: AutoInitConfig | None = None,
                    filter_cfg: FilterConfig | None = None, register_cfg=None,
                    near: np.ndarray | None = None, near_deg: float = 180.0
                    ) -> AutoInitResult:
    """The first frame's state and shape from its segmented views (see the module).

    ``near`` (a state) and ``near_deg``: the body is known to be within ``near_deg`` of
    ``near``'s (a fly found again: its last good pose and how far it can have turned since),
    so only body hypotheses within that reach are tried, and of two poses that fit about
    equally well the nearer one is taken.

    Raises RecordingError, with the numbers, when no hypothesis fits or two fit equally.
    """
    cfg = cfg or AutoInitConfig()
    fcfg = replace(filter_cfg or FilterConfig(), roll_constraint=False, full_every=1,
                   iterations=cfg.refine_iterations)
    search = _Search(cameras, targets, cfg, fcfg, register_cfg)
    shape = shape or FlyShape()
    centre, axis, length = body_axis(cameras, targets)
    if not cfg.keep_scale:
        shape = shape.scaled(float(np.clip(length / shape.length, 0.4, 2.5)))
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    frames = _body_frames(axis, cfg.rolls)
    hyps = list(enumerate(frames))  # (index: its axis direction is index // rolls, Rb)
    Rn = None
    if near is not None:
        Rn = Rotation.from_quat(np.asarray(near, float)[3:7])
        turn = np.rad2deg((Rn.inv() * Rotation.from_matrix(frames)).magnitude())
        reach = near_deg + 0.5 * 360.0 / cfg.rolls  # the grid's spacing
        hyps = [h for h, t in zip(hyps, turn, strict=True) if t <= reach] or [
            hyps[int(np.argmin(turn))]]

    def nearness(x):  # deg from the known body
        return float(np.rad2deg((Rn.inv() * Rotation.from_quat(x[3:7])).magnitude()))

    def body_state(shp, Rb):
        # the body's centre: the point of the model whose silhouette's centroid we measured
        T = centre - Rb @ (0.5 * (shp.head_tip + shp.tail))
        return make_state(T, Rotation.from_matrix(Rb).as_quat(), q0, q0)

    # the body's shape for each way the axis may point, fitted at the roll whose body
    # overlaps the body masks best
    shapes = [shape, shape]
    if cfg.fit_shape:
        coarse = FlyModel(shape, n_u=16, n_v=12, wings=False)
        for d in range(2):
            half = frames[d * cfg.rolls:(d + 1) * cfg.rolls]
            ious = [mean_iou(silhouette_iou(part_masks(coarse, body_state(shape, Rb), cameras,
                                                       targets, parts=("body", "head")),
                                            targets, parts=("body", "head"), against="body"))
                    for Rb in half]
            x = body_state(shape, half[int(np.argmax(ious))])
            shapes[d] = search.edge_matched(
                fit_body_shape(shape, x, cameras, targets, fit_length=True,
                               max_evaluations=cfg.direction_evaluations).shape, x)
    # every body hypothesis with its wings placed, ranked by the whole model's overlap
    bodies = []
    for i, Rb in hyps:
        shp = shapes[i // cfg.rolls]
        x, score = search.place(shp, body_state(shp, Rb), cfg.rotations, cfg.placement_px)
        bodies.append((score, x, shp))
    bodies.sort(key=lambda b: -b[0])
    for rank, (score, x, _) in enumerate(bodies):
        log.debug("body hypothesis %d: placement overlap %.3f", rank, score,
                  extra={"state": x, "stage": "ranked"})
    # the best few refined; the best of them finished
    cands = sorted((search.candidate(shp, x) for _, x, shp in bodies[: cfg.keep_bodies]),
                   key=lambda c: -c[0])
    iou, prec, fit, shape = search.finish(*cands[0][1:])
    # a close runner-up with another body is finished too before the winner is trusted
    other = [c for c in cands[1:] if body_turn_deg(c[1].x, fit.x) > cfg.distinct_body_deg]
    if other and other[0][0] >= iou - cfg.ambiguity_margin:
        second = search.finish(*other[0][1:], winner=fit.x)
        if second is None:
            log.debug("runner-up refined into the winner's pose",
                      extra={"state": fit.x, "stage": "runner-up"})
        else:
            log.debug("runner-up finished: overlap %.3f against %.3f", second[0], iou,
                      extra={"state": second[2].x, "stage": "runner-up"})
            apart = body_turn_deg(second[2].x, fit.x)
            tie = abs(second[0] - iou) < cfg.tie_margin and apart > cfg.distinct_body_deg
            if tie and Rn is not None:  # the nearer of the two
                if nearness(second[2].x) < nearness(fit.x):
                    iou, prec, fit, shape = second
            elif tie:
                raise RecordingError(
                    f"automatic initialization failed: two poses with bodies {apart:.0f} deg "
                    f"apart fit the masks about equally well (overlaps {iou:.3f} and "
                    f"{second[0]:.3f}); give init points (init_points.csv)")
            elif second[0] > iou:
                iou, prec, fit, shape = second
    res = fit.residual_px
    worst_wing = min(prec.values())
    if not _plausible(FlyModel(shape, n_u=16, n_v=12, n_wing=24), fit.x, cfg):
        raise RecordingError(
            "automatic initialization failed: the best pose found has a wing through the "
            "body or turned over (its leading edge below the stroke plane); give init "
            "points (init_points.csv)")
    max_res = max(cfg.max_residual_px, cfg.max_residual_bl * _length_px(shape, fit.x, cameras))
    if not (iou >= cfg.min_iou and np.isfinite(res) and res <= max_res
            and worst_wing >= cfg.min_wing_precision):
        raise RecordingError(
            f"automatic initialization failed: the best pose found overlaps the masks by "
            f"{iou:.2f} (at least {cfg.min_iou} expected), its edges are {res:.2f} px off (at "
            f"most {max_res:.2f}) and {100 * worst_wing:.0f} % of a wing lies on the "
            f"wing pixels (at least {100 * cfg.min_wing_precision:.0f} %); give init points "
            "(init_points.csv)")
    return AutoInitResult(fit.x, shape, iou, res, prec)
