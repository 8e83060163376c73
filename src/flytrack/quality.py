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
  body) turned from the previous frame;
- ``views_short``: how many views fewer than three (or than the rig's cameras, if fewer)
  the fly was seen in: where only two see it, a wing whose span lies near the plane of
  their two lines of sight (the plane both views' silhouettes of it back-project to) has
  its stroke position given by its foreshortened length alone;
- ``*_views_cut``: in how many views the part, as fitted, does not lie whole inside the
  image (:func:`views_cut`): a part the border cuts in two views of three (or in both of
  two) is seen too little to be measured, whatever its fit (the fly leaving the views).

:func:`part_statuses` turns a track's evidence into per-part statuses and the frame's
``status`` (``ok`` only when every part is). Its thresholds (:class:`QualityConfig`) were
measured on the real-flight and synthetic benchmarks (README, "Quality flags").
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from .register import GROUP_INDEX

__all__ = ["EVIDENCE", "PART_STATUS_COLUMNS", "QualityConfig", "cut_parts", "flag_cut",
           "frame_evidence", "frame_status", "judge_poses", "part_statuses", "state_evidence",
           "seen_too_little", "tracking_rules", "views_cut"]

#: the model parts each of PARTS3 is drawn with
_DRAWN = {"body": ("body", "head"), "left_wing": ("left_wing",), "right_wing": ("right_wing",)}

PARTS3 = ("body", "left_wing", "right_wing")
PART_STATUS_COLUMNS = ("body_status", "left_wing_status", "right_wing_status")
EVIDENCE = (
    "body_precision", "body_recall", "left_wing_precision", "right_wing_precision",
    "body_residual_px", "left_wing_residual_px", "right_wing_residual_px",
    "body_edges", "left_wing_edges", "right_wing_edges", "uncovered",
    "body_rate_deg_s", "left_wing_speed_deg_s", "right_wing_speed_deg_s", "views_short",
    "body_views_cut", "left_wing_views_cut", "right_wing_views_cut",
)


def _turn_deg(qa: np.ndarray, qb: np.ndarray) -> float:
    return float(np.rad2deg((Rotation.from_quat(qa).inv() * Rotation.from_quat(qb))
                            .magnitude()))


def views_cut(model, x: np.ndarray, cameras, margin_px: float) -> dict[str, int]:
    """Per part (body with head, each wing): the number of views in which the part at
    state x is not whole: some of its surface points lie behind the camera, outside the
    image or within ``margin_px`` of its border (where the registration matches no edge)."""
    pts = {p: np.concatenate([model.world_rings(x, d).reshape(-1, 3) for d in drawn])
           for p, drawn in _DRAWN.items()}
    ends = np.cumsum([len(v) for v in pts.values()])
    X = np.concatenate(list(pts.values()))
    out = dict.fromkeys(pts, 0)
    for cam in cameras:  # one projection a view, then each part's share of it
        Xc = cam.to_camera(X)
        inside = (Xc[:, 2] > 0) & cam.in_image(cam.project_camera(Xc), margin_px)
        for p, whole in zip(pts, np.logical_and.reduceat(inside, np.r_[0, ends[:-1]]),
                            strict=True):
            out[p] += int(not whole)
    return out


def frame_evidence(x: np.ndarray, prev: np.ndarray | None, dt: float, targets, masks,
                   corr, max_points_per_group: int, cut: dict | None = None
                   ) -> dict[str, float]:
    """The evidence (``EVIDENCE``) of one frame's fit at state x; ``masks`` the part masks
    of x (recover.part_masks), ``corr`` its correspondences, ``prev`` the previous frame's
    state (None on the first), ``cut`` its :func:`views_cut` (None: not known)."""
    out = dict.fromkeys(EVIDENCE, np.nan)
    for p, n in (cut or {}).items():
        out[f"{p}_views_cut"] = float(n)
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
    out["views_short"] = float(max(0, min(3, len(targets)) - views))
    if prev is not None and np.all(np.isfinite(prev)) and dt > 0:
        out["body_rate_deg_s"] = _turn_deg(prev[3:7], x[3:7]) / dt
        out["left_wing_speed_deg_s"] = _turn_deg(prev[7:11], x[7:11]) / dt
        out["right_wing_speed_deg_s"] = _turn_deg(prev[11:15], x[11:15]) / dt
    return out


def state_evidence(model, x: np.ndarray, prev: np.ndarray | None, dt: float, cameras,
                   targets, register_cfg):
    """The evidence of state x on a frame's targets when it was not just fitted (a pose
    given, found or judged): renders its part masks and registers it once. Returns the
    evidence, the correspondences, the part masks and the mean edge residual (px)."""
    from .filter import mean_residual_px
    from .recover import part_masks
    from .register import register

    masks = part_masks(model, x, cameras, targets)
    corr = register(model, x, cameras, targets, register_cfg)
    ev = frame_evidence(x, prev, dt, targets, masks, corr, register_cfg.max_points_per_group,
                        views_cut(model, x, cameras, register_cfg.border_px))
    rpx = mean_residual_px(model, x, corr) if len(corr) else float("nan")
    return ev, corr, masks, rpx


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the per-part statuses (measured: README, "Quality flags").

    A wing is flagged when its precision is below ``min_wing_precision``, its matched
    edges below ``min_wing_edges``, or it turned faster than ``max_wing_speed_deg_s`` from
    the previous frame (faster than a wing's flip at the reversals); and when more
    than ``max_uncovered`` of the appendage pixels are covered by neither wing, the wing
    that explains less of them (the lower precision, or any below ``doubt_precision``).
    Both wings are flagged in a frame seen in fewer than three views of a rig of three or
    more (``flag_views_short``; see ``views_short``). A part (body or wing) is flagged when
    it is not whole inside more than ``max_views_cut`` of the images (``*_views_cut``; None:
    never).
    The body is flagged when both wings are, when more than ``max_uncovered_body`` of the
    appendage pixels are uncovered, or when it turned faster than ``max_body_rate_deg_s``
    (above the tracker's own bound, TrackConfig.max_body_rate_deg_s: fires only without it).
    The edge residuals are evidence but no rule: in pixels, they grow with the fly's size in
    the image and with how unlike the model it is, wrong or right.
    """

    min_wing_precision: float = 0.55
    min_wing_edges: float = 0.12
    max_wing_speed_deg_s: float = 6.0e5
    max_uncovered: float = 0.45
    doubt_precision: float = 0.8
    max_uncovered_body: float = 0.6
    max_body_rate_deg_s: float = 3.5e4
    flag_views_short: bool = True
    max_views_cut: int | None = 1


def part_statuses(evidence: dict[str, np.ndarray], status: list[str],
                  cfg: QualityConfig | None = None) -> dict[str, list[str]]:
    """Per-part statuses (``PART_STATUS_COLUMNS``) and the frame's ``status`` of a track.

    A part is ``ok`` when its evidence is within every bound (:class:`QualityConfig`),
    ``poor_fit`` otherwise; a frame whose fit was not made (``predicted``, ``lost``) keeps
    that status for every part. ``status`` holds the tracker's per-frame outcome: ``ok``,
    ``poor_fit`` or ``fitted`` (a fit, judged here), ``predicted`` or ``lost``. The frame's
    status is ``ok`` only when all three parts are. Missing evidence (NaN) flags nothing.
    """
    cfg = cfg or QualityConfig()
    n = len(status)

    def get(name, fill):
        v = np.asarray(evidence.get(name, np.full(n, np.nan)), float)
        return np.where(np.isfinite(v), v, fill)

    unc = get("uncovered", 0.0)
    short = get("views_short", 0.0) > 0 if cfg.flag_views_short else np.zeros(n, bool)
    prec = {s: get(f"{s}_precision", 1.0) for s in ("left_wing", "right_wing")}
    cut = cut_parts(evidence, n, cfg)
    bad = {}
    for side, other in (("left_wing", "right_wing"), ("right_wing", "left_wing")):
        doubt = (prec[side] <= prec[other]) | (prec[side] < cfg.doubt_precision)
        bad[side] = ((prec[side] < cfg.min_wing_precision)
                     | (get(f"{side}_edges", 1.0) < cfg.min_wing_edges)
                     | (get(f"{side}_speed_deg_s", 0.0) > cfg.max_wing_speed_deg_s)
                     | ((unc > cfg.max_uncovered) & doubt) | short | cut[side])
    bad["body"] = ((bad["left_wing"] & bad["right_wing"]) | (unc > cfg.max_uncovered_body)
                   | (get("body_rate_deg_s", 0.0) > cfg.max_body_rate_deg_s) | cut["body"])
    out = {}
    fitted = np.array([s in ("ok", "poor_fit", "fitted") for s in status], bool)
    for p, col in zip(PARTS3, PART_STATUS_COLUMNS, strict=True):
        out[col] = [("poor_fit" if b else "ok") if f else s
                    for b, f, s in zip(bad[p], fitted, status, strict=True)]
    out["status"] = [s if not f else ("ok" if all(out[c][i] == "ok"
                                                  for c in PART_STATUS_COLUMNS) else "poor_fit")
                     for i, (s, f) in enumerate(zip(status, fitted, strict=True))]
    return out


def seen_too_little(cut: dict[str, int], max_views_cut: int | None) -> set[str]:
    """The parts of ``cut`` (part -> views it is not whole in, :func:`views_cut`) not whole
    in more than ``max_views_cut`` of them, seen too little to be measured (None: none);
    :func:`cut_parts` is the same rule over a track's evidence."""
    if max_views_cut is None:
        return set()
    return {p for p, n in cut.items() if n > max_views_cut}


def cut_parts(evidence: dict[str, np.ndarray], n: int, cfg: QualityConfig
              ) -> dict[str, np.ndarray]:
    """Per part, True where it is not whole in more than ``cfg.max_views_cut`` images
    (evidence ``*_views_cut``; unknown: not cut)."""
    out = {}
    for p in PARTS3:
        v = np.asarray(evidence.get(f"{p}_views_cut", np.full(n, np.nan)), float)
        limit = np.inf if cfg.max_views_cut is None else cfg.max_views_cut
        out[p] = np.where(np.isfinite(v), v, 0.0) > limit
    return out


def tracking_rules(cfg: QualityConfig) -> QualityConfig:
    """The rules the tracker's own decisions use (when to search for a lost fly, where a
    pass starts, which wing to keep): a part the border cuts is judged on its fit, and
    flagged only in the result (``flag_cut``)."""
    return replace(cfg, max_views_cut=None)


def flag_cut(evidence: dict[str, np.ndarray], parts: dict[str, list[str]], status: list[str],
             cfg: QualityConfig, keep=()) -> tuple[dict[str, list[str]], list[str]]:
    """Part statuses and frame statuses with each part that ``cut_parts`` finds flagged
    (``poor_fit``; the body too where both wings then are), except in frames ``keep`` (row
    indices: poses set by hand) and frames not fitted."""
    n = len(status)
    cut = cut_parts(evidence, n, cfg)
    parts = {c: list(v) for c, v in parts.items()}
    status = list(status)
    keep = set(keep)
    wing_cols = PART_STATUS_COLUMNS[1:]
    for i in range(n):
        if i in keep or status[i] not in ("ok", "poor_fit"):
            continue
        for p, col in zip(PARTS3, PART_STATUS_COLUMNS, strict=True):
            if cut[p][i]:
                parts[col][i] = "poor_fit"
        if all(parts[c][i] != "ok" for c in wing_cols):
            parts["body_status"][i] = "poor_fit"
        if any(parts[c][i] != "ok" for c in PART_STATUS_COLUMNS):
            status[i] = "poor_fit"
    return parts, status


def frame_status(evidence: dict[str, float], status: str = "fitted",
                 cfg: QualityConfig | None = None) -> str:
    """One frame's status from its evidence (``EVIDENCE`` -> value), as
    :func:`part_statuses` gives it in a track."""
    one = {n: np.array([v], float) for n, v in evidence.items()}
    return part_statuses(one, [status], cfg)["status"][0]


def judge_poses(rec, frames, states: np.ndarray, shape, *, cfg: QualityConfig | None = None,
                register_cfg=None, segment_cfg=None) -> dict:
    """Evidence and statuses of given poses (one per frame of ``frames``) on a recording's
    images, as the tracker judges its own fits: ``{"evidence": {...}, "status": [...],
    <part>_status: [...]}``. For poses from elsewhere (another tracker, hand digitizing)
    or held fixed."""
    from .init import registration_model
    from .pipeline import segmented_frames
    from .register import RegisterConfig
    from .segment import SegmentConfig, make_segmenters

    rc = register_cfg or RegisterConfig()
    model = registration_model(shape)
    segs = make_segmenters(rec, segment_cfg or SegmentConfig())
    states = np.asarray(states, float)
    ev = {n: np.full(len(states), np.nan) for n in EVIDENCE}
    status = []
    prev = None
    for i, (_, targets) in enumerate(segmented_frames(rec, list(frames), segs, rc,
                                                      read_workers=1)):
        x = states[i]
        if not np.all(np.isfinite(x)) or sum(t is not None for t in targets) < 2:
            status.append("lost" if not np.all(np.isfinite(x)) else "predicted")
            prev = None
            continue
        frame_ev = state_evidence(model, x, prev, 1.0 / rec.fps, rec.cameras, targets, rc)[0]
        for n, v in frame_ev.items():
            ev[n][i] = v
        status.append("fitted")
        prev = x
    out = part_statuses(ev, status, cfg)
    out["evidence"] = ev
    return out
