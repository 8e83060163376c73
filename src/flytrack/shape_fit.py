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
from scipy.optimize import minimize

from .model import FlyModel, FlyShape
from .render import render_rings

__all__ = ["ShapeFit", "body_iou", "fit_body_shape", "reshape"]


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
    mid = 0.5 * (shape.head_tip[0] + shape.tail[0])
    tip = mid + (shape.head_tip[0] - mid) * s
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


def _coverage(model: FlyModel, pose: np.ndarray, cam, box) -> np.ndarray:
    X0, Y0, X1, Y1 = box
    sil = np.zeros((Y1 - Y0, X1 - X0), np.uint8)
    for part in ("body", "head"):
        render_rings(model.world_rings(pose, part), cam, sil, box=box, antialias=True)
    return sil.astype(np.float32) / 255.0


def body_iou(shape: FlyShape, pose: np.ndarray, cameras, targets, *, n_u: int = 16,
             n_v: int = 12) -> float:
    """Mean soft IoU of the shape's body + head silhouettes and the body masks."""
    model = FlyModel(shape, n_u=n_u, n_v=n_v, n_wing=8)
    vals = []
    for cam, t in zip(cameras, targets, strict=True):
        if t is None:
            continue
        a = _coverage(model, pose, cam, t.box)
        b = t.body
        union = float(np.maximum(a, b).sum())
        if union > 0:
            vals.append(float(np.minimum(a, b).sum()) / union)
    return float(np.mean(vals)) if vals else float("nan")


def fit_body_shape(shape: FlyShape, pose: np.ndarray, cameras, targets, *,
                   fit_length: bool = True, max_evaluations: int = 300) -> ShapeFit:
    """Fit length, width profile and head size to the first frame (see the module).

    ``fit_length=False`` keeps the length (when clicked head and tail measured it: the
    masks' edges are a little inside the animal's, which biases a fitted length short by
    a few per cent, while widths fitted to the same masks are what registration needs).
    """
    inner = len(shape.body_radius) - 2
    n = 2 + inner
    before = body_iou(shape, pose, cameras, targets)
    count = [0]

    def full(p):
        return p if fit_length else np.r_[0.0, p]

    def cost(p):
        count[0] += 1
        if np.any(np.abs(p) > np.log(1.6)):  # beyond +-60 %: not this fly
            return 1.0
        return 1.0 - body_iou(reshape(shape, full(p)), pose, cameras, targets)

    res = minimize(cost, np.zeros(n if fit_length else n - 1), method="Powell",
                   options={"maxfev": max_evaluations, "xtol": 1e-3, "ftol": 1e-5})
    fitted = reshape(shape, full(res.x))
    after = 1.0 - float(res.fun)
    if not after > before:
        return ShapeFit(shape, before, before, count[0])
    return ShapeFit(fitted, before, after, count[0])
