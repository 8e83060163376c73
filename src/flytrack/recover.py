"""Detecting a lost wing and finding it again (past the paper).

The paper's tracker follows each wing from its prediction; when a prediction is far off (a
wing accelerating from rest at flap onset, a low frame rate, a reversal the prior did not
foresee) the fit locks onto the wrong edges and never comes back. Each frame, after the
update, every wing's silhouette is checked against the appendage pixels (foreground minus
body) in every view:

- ``precision``: the fraction of the wing's projected pixels off the body that lie on the
  foreground; a wing fitted to nothing has a low one;
- the appendage pixels that neither wing covers say that a wing is elsewhere.

A wing whose precision falls below ``min_precision`` is searched for: hypotheses over its
stroke position and rotation about the span (deviation at the stroke plane) are scored by
their silhouette overlap with the uncovered appendage pixels, all views at once, and the
best few are refined by short filter updates; the best fit replaces the tracker's when its
precision is clearly higher and its edge residual no worse (a margin each). In a frame
only two views see, the whole fly in both, a hypothesis is refined as the wing's
prediction, with the first frame's uncertainty, and its residual counts the edges it
matches that the tracker's fit missed (track._recover_wings).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kinematics import wing_quaternion
from .model import WING_SLICES, FlyModel
from .render import render_rings

__all__ = ["PARTS", "RecoverConfig", "WingCheck", "check_wings", "mean_iou", "part_masks",
           "score_hypotheses", "silhouette_iou", "wing_hypotheses"]

PARTS = ("body", "head", "left_wing", "right_wing")


@dataclass(frozen=True)
class RecoverConfig:
    """Options of lost-wing detection and search."""

    enabled: bool = True
    min_precision: float = 0.6
    min_gain: float = 0.1  # precision a found wing must gain to replace the tracked one
    max_cost_ratio: float = 1.25  # and its edge residual may be at most this much worse
    strokes: int = 13  # stroke positions tried, -90 .. 90 deg
    rotations: tuple = (45.0, 90.0, 135.0)  # rotations about the span tried, deg
    deviations: tuple = (0.0,)
    refine_best: int = 2
    refine_iterations: int = 3


@dataclass
class WingCheck:
    """Per wing, the precision of its silhouettes, pooled over the views that see the fly,
    and its ``overlap``: the IoU, pooled likewise, of its pixels off the body and the
    appendage pixels the other wing leaves uncovered (how well it fits the images)."""

    precision: dict
    appendage: list  # per camera: bool mask of appendage pixels over the target box, or None
    masks: list  # the part masks (:func:`part_masks`) the check was made from
    overlap: dict


def _render(model: FlyModel, x: np.ndarray, part: str, cam, box, rings=None) -> np.ndarray:
    X0, Y0, X1, Y1 = box
    sil = np.zeros((Y1 - Y0, X1 - X0), np.uint8)
    render_rings(model.world_rings(x, part) if rings is None else rings, cam, sil, box=box,
                 closed_outline=model.parts[part].closed_outline, antialias=False)
    return sil > 0


def part_masks(model: FlyModel, x: np.ndarray, cameras, targets, parts=PARTS) -> list:
    """Per view, each model part's silhouette at state x (bool over the target's box), or
    None where the view has no target. Rendered once, read by every check of a frame."""
    rings = {p: model.world_rings(x, p) for p in parts}  # the same in every view
    return [None if t is None else {p: _render(model, x, p, cam, t.box, rings[p])
                                    for p in parts}
            for cam, t in zip(cameras, targets, strict=True)]


def silhouette_iou(masks: list, targets, parts=PARTS, against: str = "fg") -> np.ndarray:
    """Per view, IoU of the union of ``parts`` and the target's ``fg`` or ``body`` mask;
    NaN for a view without a target or with nothing in either."""
    out = np.full(len(masks), np.nan)
    for c, (m, t) in enumerate(zip(masks, targets, strict=True)):
        if m is None:
            continue
        model = np.logical_or.reduce([m[p] for p in parts])
        image = getattr(t, against) > 0.5
        union = np.count_nonzero(model | image)
        if union:
            out[c] = np.count_nonzero(model & image) / union
    return out


def mean_iou(ious: np.ndarray) -> float:
    """The views' mean IoU, 0 when no view has one."""
    ious = np.asarray(ious, float)
    return float(np.mean(ious[np.isfinite(ious)])) if np.isfinite(ious).any() else 0.0


def check_wings(masks: list, targets) -> WingCheck:
    """How well each wing's silhouette lies on the foreground (see the module), from the
    part masks of a state (:func:`part_masks`)."""
    prec = {"left_wing": [], "right_wing": []}
    fit = {"left_wing": [], "right_wing": []}
    app = []
    for m, t in zip(masks, targets, strict=True):
        if m is None:
            app.append(None)
            continue
        body = m["body"] | m["head"]
        seg_body = t.body > 0.5
        fg = t.fg > 0.5
        app.append(fg & ~seg_body & ~body)
        for side, other in (("left_wing", "right_wing"), ("right_wing", "left_wing")):
            # the wing's pixels off the body (model's or image's): on the foreground?
            w = m[side] & ~body & ~seg_body
            prec[side].append((np.count_nonzero(w & fg), np.count_nonzero(w)))
            free = app[-1] & ~m[other]
            fit[side].append((np.count_nonzero(w & free), np.count_nonzero(w | free)))
    # pooled over the views: a wing seen edge-on (a sliver, where the rendering's half a
    # pixel of widening is most of it) counts as little as it shows
    return WingCheck(_pooled(prec), app, masks, _pooled(fit))


def _pooled(counts: dict) -> dict:
    """Per wing, the ratio of its (numerator, denominator) counts summed over the views;
    NaN where the denominators are all 0."""
    out = {}
    for side, v in counts.items():
        hits, n = (sum(a for a, _ in v), sum(b for _, b in v)) if v else (0, 0)
        out[side] = float(hits / n) if n else float("nan")
    return out


def wing_hypotheses(x: np.ndarray, side: str, cfg: RecoverConfig) -> np.ndarray:
    """States (H, 15): ``x`` with wing ``side`` at each (stroke, deviation, rotation)."""
    theta = np.deg2rad(np.linspace(-90.0, 90.0, cfg.strokes + 2)[1:-1])
    phi = np.deg2rad(np.asarray(cfg.deviations, float))
    psi = np.deg2rad(np.asarray(cfg.rotations, float))
    T, F, S = np.meshgrid(theta, phi, psi, indexing="ij")
    q = wing_quaternion(T.ravel(), F.ravel(), S.ravel(), side)
    out = np.repeat(x[None], len(q), axis=0)
    out[:, WING_SLICES[side]] = q
    return out


def score_hypotheses(model: FlyModel, states: np.ndarray, side: str, cameras, targets,
                     check: WingCheck) -> np.ndarray:
    """Overlap score of wing ``side`` at each state with the appendage pixels the other
    wing (as in the check's state) leaves uncovered, summed over views: IoU per view."""
    other = "right_wing" if side == "left_wing" else "left_wing"
    score = np.zeros(len(states))
    for c, (cam, t) in enumerate(zip(cameras, targets, strict=True)):
        a = check.appendage[c]
        if a is None:
            continue
        free = a & ~check.masks[c][other]
        for i, s in enumerate(states):
            w = _render(model, s, side, cam, t.box)
            inter = np.count_nonzero(w & free)
            union = np.count_nonzero(w | free)
            score[i] += inter / union if union else 0.0
    return score
