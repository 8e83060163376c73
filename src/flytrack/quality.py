"""Per-frame, per-part quality: the evidence a frame's fit leaves, and statuses from it.

Each tracked frame leaves evidence per part (body, left wing, right wing), from the images
and from the motion:

- ``*_precision``: the fraction of the part's projected pixels (off the body, for a wing)
  that lie on the foreground, pooled over the views; a part fitted to nothing has a low one;
- ``body_recall``: the fraction of the segmented body's pixels that the model's body covers;
- ``*_residual_px``: the part's mean edge distance (px), ``*_edges`` its matched edges as a
  fraction of what the views could give;
- ``uncovered``: the fraction of appendage pixels (foreground off the body) that neither
  wing covers: a wing somewhere the model is not;
- ``body_rate_deg_s``, ``*_speed_deg_s``: how fast the body and each wing (relative to the
  body) turned from the previous frame.

:func:`part_statuses` turns a track's evidence into per-part statuses and the frame's
``status`` (``ok`` only when every part is). Its thresholds (:class:`QualityConfig`) were
measured on the real-flight and synthetic benchmarks (README, "Quality flags").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .register import GROUP_INDEX

__all__ = ["EVIDENCE", "PART_STATUS_COLUMNS", "QualityConfig", "frame_evidence",
           "part_statuses"]

PARTS3 = ("body", "left_wing", "right_wing")
PART_STATUS_COLUMNS = ("body_status", "left_wing_status", "right_wing_status")
EVIDENCE = (
    "body_precision", "body_recall", "left_wing_precision", "right_wing_precision",
    "body_residual_px", "left_wing_residual_px", "right_wing_residual_px",
    "body_edges", "left_wing_edges", "right_wing_edges", "uncovered",
    "body_rate_deg_s", "left_wing_speed_deg_s", "right_wing_speed_deg_s",
)


def _turn_deg(qa: np.ndarray, qb: np.ndarray) -> float:
    return float(np.rad2deg((Rotation.from_quat(qa).inv() * Rotation.from_quat(qb))
                            .magnitude()))


def frame_evidence(x: np.ndarray, prev: np.ndarray | None, dt: float, targets, masks,
                   corr, max_points_per_group: int) -> dict[str, float]:
    """The evidence (``EVIDENCE``) of one frame's fit at state x; ``masks`` the part masks
    of x (recover.part_masks), ``corr`` its correspondences, ``prev`` the previous frame's
    state (None on the first)."""
    out = dict.fromkeys(EVIDENCE, np.nan)
    hits = {"body": 0, "left_wing": 0, "right_wing": 0}
    sizes = dict.fromkeys(hits, 0)
    rec_hit = rec_n = app_n = app_free = 0
    views = 0
    for m, t in zip(masks, targets, strict=True):
        if m is None:
            continue
        views += 1
        fg = t.fg > 0.5
        seg_body = t.body > 0.5
        body = m["body"] | m["head"]
        hits["body"] += np.count_nonzero(body & fg)
        sizes["body"] += np.count_nonzero(body)
        rec_hit += np.count_nonzero(body & seg_body)
        rec_n += np.count_nonzero(seg_body)
        wings = m["left_wing"] | m["right_wing"]
        app = fg & ~seg_body & ~body
        app_n += np.count_nonzero(app)
        app_free += np.count_nonzero(app & ~wings)
        for side in ("left_wing", "right_wing"):
            w = m[side] & ~body & ~seg_body
            hits[side] += np.count_nonzero(w & fg)
            sizes[side] += np.count_nonzero(w)
    for p in hits:
        if sizes[p]:
            out[f"{p}_precision"] = hits[p] / sizes[p]
    if rec_n:
        out["body_recall"] = rec_hit / rec_n
    if app_n:
        out["uncovered"] = app_free / app_n
    n = len(corr)
    for p in PARTS3:
        sel = corr.group == GROUP_INDEX[p] if n else np.zeros(0, bool)
        k = int(sel.sum())
        if k:
            out[f"{p}_residual_px"] = float(np.mean(np.abs(corr.offset_px[sel])))
        if views:
            out[f"{p}_edges"] = k / (max_points_per_group * views)
    if prev is not None and np.all(np.isfinite(prev)) and dt > 0:
        out["body_rate_deg_s"] = _turn_deg(prev[3:7], x[3:7]) / dt
        out["left_wing_speed_deg_s"] = _turn_deg(prev[7:11], x[7:11]) / dt
        out["right_wing_speed_deg_s"] = _turn_deg(prev[11:15], x[11:15]) / dt
    return out


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the per-part statuses (measured: README, "Quality flags")."""

    min_wing_precision: float = 0.6
    min_body_precision: float = 0.8
    min_body_recall: float = 0.6
    max_residual_px: float = 3.0
    max_uncovered: float = 0.5
    max_body_rate_deg_s: float = 2.0e4
    max_wing_speed_deg_s: float = 3.0e5


def part_statuses(evidence: dict[str, np.ndarray], status: list[str],
                  cfg: QualityConfig | None = None) -> dict[str, list[str]]:
    """Per-part statuses (``PART_STATUS_COLUMNS``) and the frame's ``status`` of a track.

    A part is ``ok`` when its evidence is within every bound, ``poor_fit`` otherwise; a
    frame whose fit was not made (``predicted``, ``lost``) keeps that status for every part.
    The frame's status is ``ok`` only when all three parts are.
    """
    cfg = cfg or QualityConfig()
    n = len(status)

    def get(name):
        return np.asarray(evidence.get(name, np.full(n, np.nan)), float)

    def above(name, limit):  # NaN (no evidence) does not flag
        v = get(name)
        return np.isfinite(v) & (v > limit)

    def below(name, limit):
        v = get(name)
        return np.isfinite(v) & (v < limit)

    bad = {
        "body": below("body_precision", cfg.min_body_precision)
        | below("body_recall", cfg.min_body_recall)
        | above("body_residual_px", cfg.max_residual_px)
        | above("body_rate_deg_s", cfg.max_body_rate_deg_s),
    }
    for side in ("left_wing", "right_wing"):
        bad[side] = (below(f"{side}_precision", cfg.min_wing_precision)
                     | above(f"{side}_residual_px", cfg.max_residual_px)
                     | above(f"{side}_speed_deg_s", cfg.max_wing_speed_deg_s)
                     | above("uncovered", cfg.max_uncovered))
    out = {}
    fitted = np.array([s in ("ok", "poor_fit") for s in status], bool)
    for p, col in zip(PARTS3, PART_STATUS_COLUMNS, strict=True):
        out[col] = [("poor_fit" if b else "ok") if f else s
                    for b, f, s in zip(bad[p], fitted, status, strict=True)]
    out["status"] = [s if not f else ("ok" if all(out[c][i] == "ok"
                                                  for c in PART_STATUS_COLUMNS) else "poor_fit")
                     for i, (s, f) in enumerate(zip(status, fitted, strict=True))]
    return out
