"""Fitting the body's shape to the animal on the first frame (the paper's Fig. 5).

With the pose held fixed, the body's length along its axis, the width profile (a factor on
each inner control value of the radius profile) and the head's size are chosen so that
the model's body and head silhouettes match the segmented body masks of every view. The
objective is a soft silhouette overlap (coverage-weighted IoU of the anti-aliased model
against the lightly blurred masks), smooth enough for a derivative-free search
(scipy's Powell). Length changes scale the body along its axis about the body's centre;
the wing hinges move with it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from .init import registration_model
from .model import FlyModel, FlyShape
from .register import register
from .render import bounding_box, fill_projected

__all__ = ["ShapeFit", "body_iou", "fit_body_shape", "fit_wing_profile", "fit_wing_scale",
           "grow_body", "match_body_to_edges", "model_iou", "reshape", "scale_wings",
           "wing_iou", "wing_profile"]


@dataclass
class ShapeFit:
    shape: FlyShape
    iou_before: float
    iou_after: float
    evaluations: int


def reshape(shape: FlyShape, params: np.ndarray) -> FlyShape:
    """The shape with parameters applied: ``[log length, log radius_1..k, log head]``.

    ``length`` scales x (along the body) of the centreline, head and hinges about the
    head-tail midpoint; the radius factors multiply the inner radius control values (the
    end values stay 0); ``head`` scales the head's radius and length about its tip, so that
    the body's length (head tip to abdomen tip) is the length factor's alone.
    """
    p = np.asarray(params, float)
    s = float(np.exp(p[0]))
    inner = len(shape.body_radius) - 2
    rad = np.asarray(shape.body_radius, float).copy()
    rad[1:-1] *= np.exp(p[1:1 + inner])
    h = float(np.exp(p[1 + inner]))
    upright = replace(shape, axis_pitch_deg=0.0)  # in the body's own geometry
    mid = 0.5 * (upright.head_tip[0] + upright.tail[0])
    tip = mid + (upright.head_tip[0] - mid) * s
    head_back = tip - shape.head_length * s * h
    return replace(
        shape,
        centerline=tuple((mid + (x - mid) * s, z) for x, z in shape.centerline),
        body_radius=tuple(rad),
        head_start=head_back,
        head_length=shape.head_length * s * h,
        head_radius=tuple(r * h for r in shape.head_radius),
        hinge=(mid + (shape.hinge[0] - mid) * s, shape.hinge[1], shape.hinge[2]),
    )


def _mask_boxes(targets, against: str) -> list:
    """Per view, the box (x0, y0, x1, y1) of the target's ``against`` mask in the image, or
    None where the view has no target or nothing in the mask."""
    out = []
    for t in targets:
        ys, xs = np.nonzero(getattr(t, against) > 0) if t is not None else ((), ())
        if len(xs) == 0:
            out.append(None)
            continue
        x0, y0 = t.box[:2]
        out.append((x0 + int(xs.min()), y0 + int(ys.min()), x0 + int(xs.max()) + 1,
                    y0 + int(ys.max()) + 1))
    return out


def _target_boxes(targets) -> list:
    """Per view, the target's whole box (None without a target): as :func:`_mask_boxes`
    gives, for comparing over the whole of it."""
    return [None if t is None else tuple(t.box) for t in targets]


def _view_ious(model: FlyModel, pose: np.ndarray, cameras, targets, parts, against: str,
               boxes: list, cache: dict | None = None) -> list[float]:
    """Per view with a target and a mask, the soft IoU of the model's ``parts`` (anti-aliased
    coverage) at ``pose`` and the target's ``against`` mask (``body``, ``fg``, or
    ``appendage``: the foreground and the model's coverage both off the image's body),
    compared over the box holding both (``boxes``: :func:`_mask_boxes`, or
    :func:`_target_boxes`). ``cache``, a dict, keeps what the comparison needs of each
    target and box from call to call (a search over shapes at the same frames)."""
    vals = []
    rings = [model.world_rings(pose, p) for p in parts]  # the same in every view
    sizes = np.cumsum([r.shape[0] * r.shape[1] for r in rings])[:-1]
    points = np.concatenate([r.reshape(-1, 3) for r in rings])
    for cam, t, mb in zip(cameras, targets, boxes, strict=True):
        if t is None or mb is None:
            continue
        Xc = cam.to_camera(points)
        px = cam.project_camera(Xc)
        # each part wholly in front of the camera (a NaN depth is not)
        front = (np.minimum.reduceat(Xc[:, 2], np.r_[0, sizes]) > 0).tolist()
        bx = bounding_box(px, cam, pad=2) if any(front) else (0, 0, 0, 0)
        X0, Y0, X1, Y1 = t.box
        if bx[2] <= bx[0]:  # nothing of the model in the image: the mask's box alone
            bx = mb
        x0, y0 = max(min(mb[0], bx[0]), X0), max(min(mb[1], bx[1]), Y0)
        x1, y1 = min(max(mb[2], bx[2]), X1), min(max(mb[3], bx[3]), Y1)
        sil = np.zeros((y1 - y0, x1 - x0), np.uint8)
        for p, r, q, ok in zip(parts, rings, np.split(px, sizes), front, strict=True):
            if ok:  # a part behind or through the camera: nothing sensible to draw
                fill_projected(q.reshape(r.shape[:2] + (2,)), sil, (x0, y0, x1, y1),
                               closed_outline=model.parts[p].closed_outline,
                               antialias=True)
        crop = (slice(y0 - Y0, y1 - Y0), slice(x0 - X0, x1 - X0))
        if against == "appendage":  # both off the image's body
            key = (id(t), x0, y0, x1, y1)
            found = None if cache is None else cache.get(key)
            if found is None or found[0] is not t:
                off_body = 1.0 - t.body[crop]
                found = (t, off_body / 255.0, t.fg[crop] * off_body)
                if cache is not None:
                    cache[key] = found
            a = sil.astype(np.float32) * found[1]
            m = found[2]
        else:
            a = sil.astype(np.float32) / 255.0
            m = getattr(t, against)[crop]
        union = float(np.maximum(a, m).sum())
        if union > 0:
            vals.append(float(np.minimum(a, m).sum()) / union)
    return vals


def model_iou(shape: FlyShape, pose: np.ndarray, cameras, targets, *,
              parts=("body", "head"), against: str = "body", n_u: int = 16, n_v: int = 12,
              n_wing: int = 8, mask_boxes: list | None = None) -> float:
    """Mean soft IoU over the views of the shape's ``parts`` silhouettes (anti-aliased
    coverage) and the targets' ``against`` masks (``"body"`` or ``"fg"``;
    :func:`_view_ious`).

    Only the box holding both the mask and the model is compared (``mask_boxes``, from
    :func:`_mask_boxes`, saves finding the masks' boxes again on every call)."""
    model = FlyModel(shape, n_u=n_u, n_v=n_v, n_wing=n_wing,
                     wings=any(p in ("left_wing", "right_wing") for p in parts))
    boxes = _mask_boxes(targets, against) if mask_boxes is None else mask_boxes
    vals = _view_ious(model, pose, cameras, targets, parts, against, boxes)
    return float(np.mean(vals)) if vals else float("nan")


def body_iou(shape: FlyShape, pose: np.ndarray, cameras, targets, *, n_u: int = 16,
             n_v: int = 12) -> float:
    """Mean soft IoU of the shape's body + head silhouettes and the body masks."""
    return model_iou(shape, pose, cameras, targets, n_u=n_u, n_v=n_v)


def grow_body(shape: FlyShape, d: float) -> FlyShape:
    """The shape with its body and head ``d`` mm thicker all round (the inner radius control
    values; none below a tenth of itself) and ``d`` mm longer at each end."""
    out = {}
    for name in ("body_radius", "head_radius"):
        r = np.asarray(getattr(shape, name), float).copy()
        r[1:-1] = np.maximum(r[1:-1] + d, 0.1 * r[1:-1])
        out[name] = tuple(r)
    upright = replace(shape, axis_pitch_deg=0.0)
    extent = upright.head_tip[0] - upright.tail[0]
    k = max(extent + 2 * d, 0.5 * extent) / extent
    return reshape(replace(shape, **out), np.r_[np.log(k), np.zeros(len(shape.body_radius) - 2),
                                               0.0])


def match_body_to_edges(shape: FlyShape, pose: np.ndarray, cameras, targets, *,
                        register_cfg=None, max_px: float = 2.0) -> tuple[FlyShape, float]:
    """The shape with its body grown (or thinned) by the median offset (px, at most
    ``max_px``) of registration's body edges at ``pose``, and that offset.

    A shape fitted to the body masks is thinner than the edges registration finds (the
    animal's blended outline pixels are classed as appendage), and registration then pulls
    the pose off the animal to make up for it."""
    corr = register(registration_model(shape), pose, cameras, targets, register_cfg)
    body = corr.group == 0
    if np.count_nonzero(body) < 20:
        return shape, 0.0
    px = float(np.clip(np.median(corr.offset_px[body]), -max_px, max_px))
    return grow_body(shape, px * float(np.median(corr.mm_per_px[body]))), px


def scale_wings(shape: FlyShape, k: float) -> FlyShape:
    """The shape with both wings ``k`` times as large (about their hinges)."""
    return replace(shape, wing_outline=tuple((x * k, y * k) for x, y in shape.wing_outline))


def fit_wing_scale(shape: FlyShape, pose: np.ndarray, cameras, targets, *,
                   bounds: tuple = (0.6, 1.6)) -> ShapeFit:
    """The wings' size (one factor about the hinges, the pose held) whose whole-model
    silhouettes match the foreground best; the body as it is."""
    parts = ("body", "head", "left_wing", "right_wing")
    boxes = _mask_boxes(targets, "fg")

    def iou(log_k):
        return model_iou(scale_wings(shape, float(np.exp(log_k))), pose, cameras, targets,
                         parts=parts, against="fg", n_wing=32, mask_boxes=boxes)

    before = iou(0.0)
    res = minimize_scalar(lambda v: -iou(v), bounds=np.log(bounds), method="bounded",
                          options={"xatol": 0.01})
    after = -float(res.fun)
    if not after > before:
        return ShapeFit(shape, before, before, int(res.nfev) + 1)
    return ShapeFit(scale_wings(shape, float(np.exp(res.x))), before, after, int(res.nfev) + 1)


def fit_body_shape(shape: FlyShape, pose: np.ndarray, cameras, targets, *,
                   fit_length: bool = True, max_evaluations: int = 300) -> ShapeFit:
    """Fit length, width profile and head size to the first frame (see the module).

    ``fit_length=False`` keeps the length (when clicked head and tail measured it: the
    masks' edges are a little inside the animal's, which biases a fitted length short by
    a few per cent, while widths fitted to the same masks are what registration needs).
    """
    inner = len(shape.body_radius) - 2
    n = 2 + inner
    boxes = _mask_boxes(targets, "body")
    before = model_iou(shape, pose, cameras, targets, mask_boxes=boxes)
    count = [0]

    def full(p):
        return p if fit_length else np.r_[0.0, p]

    def cost(p):
        count[0] += 1
        if np.any(np.abs(p) > np.log(1.6)):  # beyond +-60 %: not this fly
            return 1.0
        return 1.0 - model_iou(reshape(shape, full(p)), pose, cameras, targets,
                               mask_boxes=boxes)

    res = minimize(cost, np.zeros(n if fit_length else n - 1), method="Powell",
                   options={"maxfev": max_evaluations, "xtol": 1e-3, "ftol": 1e-5})
    fitted = reshape(shape, full(res.x))
    after = 1.0 - float(res.fun)
    if not after > before:
        return ShapeFit(shape, before, before, count[0])
    return ShapeFit(fitted, before, after, count[0])


def wing_profile(shape: FlyShape, c1: float, c2: float) -> FlyShape:
    """The shape with its wings' chord redistributed along the span: each outline control
    point's chord coordinate times ``exp(c1 u + c2 u^2)``, u = span fraction - 1/2 (c1 < 0
    moves the wing's area toward the hinge, c2 > 0 narrows its middle relative to its
    ends); span, hinge and the leading/trailing-edge split are kept."""
    w = np.asarray(shape.wing_outline, float)
    u = w[:, 1] / shape.wing_length - 0.5
    x = w[:, 0] * np.exp(c1 * u + c2 * u * u)
    return replace(shape, wing_outline=tuple(zip(x.tolist(), w[:, 1].tolist(), strict=True)))


def wing_iou(shape: FlyShape, poses, cameras, frames_targets, *, n_wing: int = 32,
             mask_boxes: list | None = None, cache: dict | None = None) -> float:
    """Mean soft IoU, over frames and views, of both wings' silhouettes and the appendage
    pixels, both off the image's body (a wing over the body does not show): how well the
    wings' outline explains the wing pixels at the given poses, compared over each view's
    whole target box (``mask_boxes``: per frame, :func:`_target_boxes`; ``cache``: as
    :func:`_view_ious`'s)."""
    model = FlyModel(shape, n_u=4, n_v=4, n_wing=n_wing, wings=True)
    boxes = mask_boxes or [_target_boxes(t) for t in frames_targets]
    vals = [v for pose, targets, b in zip(poses, frames_targets, boxes, strict=True)
            for v in _view_ious(model, pose, cameras, targets, ("left_wing", "right_wing"),
                                "appendage", b, cache)]
    return float(np.mean(vals)) if vals else float("nan")


def fit_wing_profile(shape: FlyShape, poses, cameras, frames_targets, *,
                     bound: float = 3.0, max_evaluations: int = 120) -> ShapeFit:
    """The wings' chord distribution along the span (:func:`wing_profile`) that best
    explains the wing pixels of several frames at their tracked poses (:func:`wing_iou`,
    Powell). One frame's wings leave the outline undetermined (their rotation about the
    span trades against it); over many wingbeat phases and views it is not."""
    count = [0]
    boxes = [_target_boxes(t) for t in frames_targets]  # the same at every call
    cache = {}  # and the targets' masks off the body

    def cost(c):
        count[0] += 1
        if np.any(np.abs(c) > bound):
            return 1.0
        v = wing_iou(wing_profile(shape, *c), poses, cameras, frames_targets,
                     mask_boxes=boxes, cache=cache)
        return 1.0 - v if np.isfinite(v) else 1.0

    before = 1.0 - cost(np.zeros(2))
    res = minimize(cost, np.zeros(2), method="Powell",
                   options={"maxfev": max_evaluations, "xtol": 1e-2, "ftol": 1e-4})
    after = 1.0 - float(res.fun)
    if not after > before:
        return ShapeFit(shape, before, before, count[0])
    return ShapeFit(wing_profile(shape, *res.x), before, after, count[0])
