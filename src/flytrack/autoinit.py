"""Automatic initialization: the first frame's pose from the masks alone (past the paper).

1. Body centre and axis: in every view the body mask's centroid and principal axis (image
   moments of its largest blob). The centroids' rays meet near the body's centre
   (least-squares triangulation); each view's axis line and its camera centre span a
   plane that holds the 3D axis, so the axis is the direction most orthogonal to all the
   planes' normals (the smallest singular vector, views weighted by how elongated the body
   looks in them). The body length comes from the views' apparent lengths.
2. What silhouettes cannot tell directly (head or tail first, roll, upside down) is
   resolved by hypotheses: both directions of the axis times ``rolls`` rolls about it,
   each scored by the overlap of the model's body and head with the body masks.
3. For the best body hypotheses, each wing is placed by the best-overlapping of a grid of
   stroke positions and rotations about the span (as when a lost wing is searched for),
   then the whole pose is refined by filter updates; the hypothesis that fits best wins.
4. The result is judged: a silhouette overlap below ``min_iou`` or a mean edge residual
   above ``max_residual_px`` is a failure, reported with its numbers, never a silent start.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .camera import triangulate
from .errors import RecordingError
from .filter import FilterConfig, update
from .model import FlyModel, FlyShape, make_state
from .recover import (
    RecoverConfig,
    check_wings,
    mean_iou,
    part_masks,
    score_hypotheses,
    silhouette_iou,
    wing_hypotheses,
)
from .register import register
from .shape_fit import fit_body_shape

__all__ = ["AutoInitConfig", "AutoInitResult", "auto_initialize", "body_axis"]


@dataclass(frozen=True)
class AutoInitConfig:
    rolls: int = 12
    keep_bodies: int = 8
    refine_iterations: int = 6
    final_iterations: int = 12
    min_iou: float = 0.7
    max_residual_px: float = 2.0
    min_wing_precision: float = 0.7
    fit_shape: bool = True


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
    cents, normals, weights, seen = [], [], [], []
    lengths = []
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
        seen.append(cam)
        lengths.append((cam, c_img, a, length))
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
    for cam, _c, _a, length in lengths:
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


def _place_wings(coarse: FlyModel, x: np.ndarray, cameras, targets, rc: RecoverConfig, *,
                 keep_current: bool = False) -> np.ndarray:
    """x with each wing at its best-overlapping hypothesis (the current one among them if
    ``keep_current``), left wing first, the right then placed against it."""
    for side in ("left_wing", "right_wing"):
        check = check_wings(part_masks(coarse, x, cameras, targets), targets)
        hyp = wing_hypotheses(x, side, rc)
        if keep_current:
            hyp = np.concatenate([x[None], hyp])
        x = hyp[int(np.argmax(score_hypotheses(coarse, hyp, side, cameras, targets, check)))]
    return x


def auto_initialize(cameras, targets, shape: FlyShape | None = None, *,
                    cfg: AutoInitConfig | None = None,
                    filter_cfg: FilterConfig | None = None, register_cfg=None,
                    recover_cfg: RecoverConfig | None = None) -> AutoInitResult:
    """The first frame's state and shape from its segmented views (see the module).

    Raises RecordingError, with the numbers, when no hypothesis fits.
    """
    from .init import registration_model

    cfg = cfg or AutoInitConfig()
    rc = recover_cfg or RecoverConfig()
    fcfg = replace(filter_cfg or FilterConfig(), roll_constraint=False, full_every=1,
                   iterations=cfg.refine_iterations)
    shape = shape or FlyShape()
    centre, axis, length = body_axis(cameras, targets)
    shape = shape.scaled(float(np.clip(length / shape.length, 0.4, 2.5)))
    coarse = FlyModel(shape, n_u=16, n_v=12, n_wing=24)
    q_wing = {"left_wing": np.array([0, 0, 0, 1.0]), "right_wing": np.array([0, 0, 0, 1.0])}
    bodies = []
    for Rb in _body_frames(axis, cfg.rolls):
        # the body's centre: the point of the model whose silhouette's centroid we measured
        T = centre - Rb @ (0.5 * (shape.head_tip + shape.tail))
        x = make_state(T, Rotation.from_matrix(Rb).as_quat(), q_wing["left_wing"],
                       q_wing["right_wing"])
        masks = part_masks(coarse, x, cameras, targets, parts=("body", "head"))
        body_iou = silhouette_iou(masks, targets, parts=("body", "head"), against="body")
        bodies.append((mean_iou(body_iou), x))
    bodies.sort(key=lambda b: -b[0])
    model = registration_model(shape)
    P0 = np.diag(np.r_[np.full(3, 0.1), np.full(4, 0.1), np.full(8, 0.3)] ** 2)

    def correspond(x):
        return register(model, x, cameras, targets, register_cfg)

    def judge(x):
        # silhouette overlap, and how well each wing lies on the foreground: one rendering
        masks = part_masks(model, x, cameras, targets)
        return mean_iou(silhouette_iou(masks, targets)), check_wings(masks, targets).precision

    best = None
    for _, x in bodies[: cfg.keep_bodies]:
        fit = update(model, _place_wings(coarse, x, cameras, targets, rc), P0, correspond, fcfg)
        iou, prec = judge(fit.x)
        score = iou * np.nanmean(list(prec.values()))
        if best is None or score > best[0]:
            best = (score, fit)
    _, fit = best
    if cfg.fit_shape:
        shape = fit_body_shape(shape, fit.x, cameras, targets, fit_length=True).shape
        model = registration_model(shape)
        coarse = FlyModel(shape, n_u=16, n_v=12, n_wing=24)
    # a second look for each wing from the refined body, then a longer fit; the roll is
    # helped by the wings' symmetry (the paper's constraint, bounded steps)
    x = _place_wings(coarse, fit.x, cameras, targets, rc, keep_current=True)
    final = replace(fcfg, iterations=cfg.final_iterations, roll_constraint=True)
    fit = update(model, x, P0, correspond, final)
    iou, prec = judge(fit.x)
    res = fit.residual_px
    worst_wing = min(prec.values())
    if not (iou >= cfg.min_iou and np.isfinite(res) and res <= cfg.max_residual_px
            and worst_wing >= cfg.min_wing_precision):
        raise RecordingError(
            f"automatic initialization failed: the best pose found overlaps the masks by "
            f"{iou:.2f} (at least {cfg.min_iou} expected), its edges are {res:.2f} px off (at "
            f"most {cfg.max_residual_px}) and {100 * worst_wing:.0f} % of a wing lies on the "
            f"wing pixels (at least {100 * cfg.min_wing_precision:.0f} %); give init points "
            "(init_points.csv)")
    return AutoInitResult(fit.x, shape, iou, res, prec)
