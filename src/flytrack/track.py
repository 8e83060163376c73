"""The tracker: segmentation -> motion prior -> registration + SPKF, frame by frame.

This module only orchestrates (DESIGN.md's data flow); each step lives in its own module.
Frames are decoded ahead in threads while the tracker works. Every frame gets a status:

- ``ok``: fitted, residual and silhouette overlap within bounds;
- ``poor_fit``: fitted, but the mean residual or the model/mask overlap says the fit is bad;
- ``predicted``: too few edges to fit (fly out of view, every camera empty): the pose is
  the motion prior's prediction and its covariance grows;
- ``lost``: more than ``max_predicted`` frames in a row predicted; the poses go on being
  predicted but should not be used.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .autoinit import auto_initialize
from .errors import RecordingError
from .filter import FilterConfig, missed_edges_cost, process_noise, update
from .init import pose_from_landmarks, registration_model, triangulate_init_points
from .io import Recording
from .kinematics import finite_runs
from .model import WING_SIDES, WING_SLICES, FlyModel, FlyShape, body_turn_deg, wing_turn_deg
from .pipeline import TargetStore, segmented_frames
from .prior import MotionDatabase, OwnWingbeats, constant_velocity
from .quality import (
    EVIDENCE,
    PART_STATUS_COLUMNS,
    QualityConfig,
    flag_cut,
    frame_evidence,
    frame_status,
    part_statuses,
    seen_too_little,
    state_evidence,
    tracking_rules,
    views_cut,
)
from .recover import (
    RecoverConfig,
    check_wings,
    part_masks,
    score_hypotheses,
    silhouette_iou,
    wing_hypotheses,
)
from .register import GROUP_INDEX, RegisterConfig, register, research
from .repair import RepairConfig, lost_run_stop
from .segment import SegmentConfig, make_segmenters
from .shape_fit import fit_body_shape, fit_wing_profile
from .span_search import SpanSearchConfig, search_span_rotations
from .wingflip import FlipConfig, flip_result

__all__ = ["STATUSES", "TrackConfig", "TrackResult", "track_recording"]

STATUSES = ("ok", "poor_fit", "predicted", "lost")


@dataclass(frozen=True)
class TrackConfig:
    """Options of the tracker (each component has its own config)."""

    filter: FilterConfig = field(default_factory=FilterConfig)
    register: RegisterConfig = field(default_factory=RegisterConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    wing_hypotheses: int = 8
    init_iterations: int = 15
    init_refit_iterations: int = 8
    hypothesis_deg: float = 4.0
    hypothesis_iterations: int = 2
    # also a short fit from the wings held where they were, when the prediction moves a
    # wing more than this (deg; None: never; see the tracker's loop)
    hold_deg: float | None = 4.0
    # in a frame only two views see, a rival start (the wings held, constant velocity)
    # replaces the prediction only where its residual is this fraction lower: two views'
    # edges tell the starts apart less, and held wings that fit them about as well lag the
    # wingbeat by frames (None: the lowest residual wins, as with more views)
    two_view_rival_margin: float | None = 0.05
    init_sigma_mm: float = 0.05
    init_sigma_body_rad: float = 0.05
    init_sigma_wing_rad: float = 0.15
    # the per-part statuses' thresholds (quality.py)
    quality: QualityConfig = field(default_factory=QualityConfig)
    # a lost fly searched for again and tracked from both sides (repair.py)
    repair: RepairConfig = field(default_factory=RepairConfig)
    max_predicted: int = 10
    # threads decoding frames (0: read and segment in turn, in the tracker's thread), and
    # whether to segment in a child process where possible (pipeline.py)
    read_workers: int = 1
    segment_process: bool = True
    # each frame's segmentation as the track's first pass over it in each direction made
    # it, kept (up to this many MB) for the passes after: segmented once each way
    # (pipeline.TargetStore). 0, the default, segments every pass anew: with 512 the
    # default take-off tracked 14 % faster, but the real flights at 3000 frames/s lost the
    # fly far more often (README, "Each frame segmented once each way")
    targets_memory_mb: float = 0.0
    # fit the body's width profile and head to the first frame's masks: it makes the
    # silhouettes match better (benchmarks/init.py) but the masks' edges sit a little inside
    # the animal's, and on fast escapes the fitted body tracked worse; off by default
    fit_shape: bool = False
    auto_init: bool = False  # initialize from the masks even when there are init points
    # where the masks alone do not give the first frame's pose (wings folded over the
    # body at a take-off), the start is sought every ``auto_start_every`` frames, up to
    # ``auto_start_tries`` times, and the frames before it are tracked backwards
    auto_start_every: int = 5
    auto_start_tries: int = 30
    # between full registrations, search the body's edges again from the same model points
    # instead of re-rendering its occluding contour (15-25 % faster; mixed on hard cases)
    refine_by_search: bool = False
    recover: RecoverConfig = field(default_factory=RecoverConfig)
    # the whole recording tracked backwards too, from the last ok frame, and each frame's
    # wing taken from that pass where it fits the images better (see _wings_both_ways)
    both_ways: bool = True
    both_ways_body_deg: float = 10.0  # where the two passes' bodies agree this well
    both_ways_body_bl: float = 0.12  # and this close (body lengths)
    # it starts where the last run of ok frames this long ends (ms; 8 frames at 6000
    # frames/s, 4 at 3000: at a lower rate a wingbeat has fewer frames, and fewer in a row
    # are ok)
    both_ways_start_ms: float = 1.3
    # and starts again from the track's pose where its frames have been flagged, their
    # body unlike the track's ok one, this many frames in a row (it lost the fly; 0: never)
    both_ways_restart: int = 4
    # each wing's rotation about its span searched again where its edges fit badly, once
    # the track is done (span_search.py)
    span_search: SpanSearchConfig = field(default_factory=SpanSearchConfig)
    # each wing's turn-over about its span resolved over the whole track (wingflip.py)
    flip: FlipConfig = field(default_factory=FlipConfig)
    # no fly turns its body faster than this (real take-offs and escapes: up to about
    # 2e4 deg/s); a fit that does was dragged by a wing: fitted again with the wings kept
    # from moving the body, and the body's turn bounded to this
    max_body_rate_deg_s: float | None = 3.0e4
    # the body's turn is not carried on into a frame whose predicted pose has a part (body,
    # or either wing) not whole in more than this many views: a fly leaving the views is
    # seen too little to measure its turn (the quality rules flag such a part, as
    # QualityConfig.max_views_cut), and a turn carried on from frames seen so little drifts
    # the body away (None: always carried on)
    hold_body_views_cut: int | None = 1
    # the wings' chord distribution along the span fitted to the fly (shape_fit.py's
    # fit_wing_profile) from ``fit_wings_frames`` ok frames of the first pass, every
    # ``fit_wings_stride``-th, at their tracked poses; the rest is tracked with it when it
    # explains the wing pixels better by ``fit_wings_min_gain`` (IoU)
    fit_wings: bool = True
    fit_wings_frames: int = 16
    fit_wings_stride: int = 2
    fit_wings_min_gain: float = 0.01
    # from clicks, the body axis is the clicked head-tail line: once the track is done, its
    # body frame is turned about its y axis, and the model's outline back within it, so
    # that the outline stays where it is and the frame's head-tail line has the clicked
    # line's pitch at the clicked frame (as the backward pass found that frame, where it
    # ran); the model's straight body fits a humped, drooping fly pitched, and a
    # digitizer's body axis is the head-tail line. Not by more than this (deg; None: the
    # model's own axis)
    click_axis_max_deg: float | None = 15.0
    # the wings predicted from the track's own wingbeats before where it has them
    # (prior.OwnWingbeats), the database elsewhere; with a database only (no --no-prior)
    own_wingbeats: bool = True

    def one_pass(self) -> TrackConfig:
        """These options for one pass of a larger track (the repair's, the two ways from a
        later start): no repair of its own, no turn-over and no flags for parts cut by the
        border, which the whole track gets once, and the wings' outline as the track has
        it."""
        return replace(self, repair=replace(self.repair, enabled=False),
                       flip=replace(self.flip, enabled=False), fit_wings=False,
                       span_search=replace(self.span_search, enabled=False),
                       both_ways=False, quality=tracking_rules(self.quality))


@dataclass
class TrackResult:
    """Per-frame results of a tracked recording (N frames, C cameras)."""

    frames: np.ndarray
    fps: float
    state: np.ndarray  # (N, 15)
    covariance: np.ndarray  # (N, 15, 15)
    residual_px: np.ndarray  # (N,)
    correspondences: np.ndarray  # (N, C)
    iou: np.ndarray  # (N, C)
    status: list[str]
    iterations: np.ndarray
    used_prior: np.ndarray  # (N,) bool: a prior (the database or the own wingbeats) predicted
    shape: FlyShape
    camera_names: list[str]
    timing: dict[str, float]
    message: str = ""
    #: views unusable for a frame: {"camera", "frame", "why"}
    view_notes: list = field(default_factory=list)
    #: frames whose pose a person set (keyframes.py), kept as set
    keyframes: list = field(default_factory=list)
    #: per-part statuses (quality.PART_STATUS_COLUMNS -> list of N) and their evidence
    #: (quality.EVIDENCE -> (N,) arrays)
    part_status: dict = field(default_factory=dict)
    evidence: dict = field(default_factory=dict)
    #: frames where the fly, lost, was found again from the masks (repair.py)
    found_again: list = field(default_factory=list)
    #: wing -> frames where the tracked wing was turned over about its span (wingflip.py)
    turned_over: dict = field(default_factory=dict)
    #: wing -> frames whose wing the search about its span changed (span_search.py)
    span_searched: dict = field(default_factory=dict)
    #: the frame the automatic start found the fly at, when not the first (the frames
    #: before it tracked backwards from it)
    started_at: int | None = None
    #: the clicked head and tail (world) of the first frame ("frame"), when the track
    #: started from them: the body axis it is turned to once done (with_clicked_axis)
    clicked: dict | None = None

    @property
    def n(self) -> int:
        return len(self.frames)


def _initial_covariance(cfg: TrackConfig) -> np.ndarray:
    d = np.r_[np.full(3, cfg.init_sigma_mm), np.full(4, cfg.init_sigma_body_rad / 2),
              np.full(8, cfg.init_sigma_wing_rad / 2)]
    return np.diag(d * d)


def _wing_costs(model: FlyModel, x: np.ndarray, cameras, targets, rcfg) -> dict[str, float]:
    """Registration cost of each wing at state x: mean |edge offset|, gaps at the gate."""
    corr = register(model, x, cameras, targets, rcfg)
    out = {}
    for side in ("left_wing", "right_wing"):
        sel = corr.group == GROUP_INDEX[side]
        n = int(sel.sum())
        off = np.abs(corr.offset_px[sel])
        expected = rcfg.max_points_per_group * 0.5 * sum(t is not None for t in targets)
        missing = max(expected - n, 0.0)
        out[side] = float((off.sum() + missing * rcfg.search_px) / max(n + missing, 1))
    return out


def initial_state(rec: Recording, targets, shape: FlyShape | None, cfg: TrackConfig
                  ) -> tuple[np.ndarray, FlyShape]:
    """The first frame's state from the recording's init points, wing rotation resolved;
    without init points (or with ``cfg.auto_init``) from the masks alone (autoinit.py).

    Points give each wing's span but not its rotation about the span. Each of
    ``wing_hypotheses`` rotations is fitted to the first frame (a short filter update from
    the clicked pose) and each wing keeps the rotation whose fit matches its silhouette
    best.
    """
    if rec.init_points is None or cfg.auto_init:
        try:
            found = auto_initialize(rec.cameras, targets, shape, filter_cfg=cfg.filter,
                                    register_cfg=cfg.register)
        except RecordingError as exc:
            raise RecordingError(f"{rec.path}: {exc}") from None
        return found.state, found.shape
    X = triangulate_init_points(rec.cameras, rec.init_points, source=f"{rec.path} init points")
    _, shape = pose_from_landmarks(X, shape)
    model = registration_model(shape)
    P0 = _initial_covariance(cfg)
    quick = replace(cfg.filter, iterations=4, full_every=1, roll_constraint=False)

    def correspond(x):
        return register(model, x, rec.cameras, targets, cfg.register)

    best = {"left_wing": (np.inf, None), "right_wing": (np.inf, None)}
    for psi in np.linspace(0.0, 2 * np.pi, cfg.wing_hypotheses, endpoint=False):
        x, _ = pose_from_landmarks(X, shape, psi_left=psi, psi_right=psi, rescale=False)
        fit = update(model, x, P0, correspond, quick).x
        costs = _wing_costs(model, fit, rec.cameras, targets, cfg.register)
        for side, c in costs.items():
            if c < best[side][0]:
                best[side] = (c, fit)
    x = best["left_wing"][1].copy()
    x[11:15] = best["right_wing"][1][11:15]
    if cfg.fit_shape:
        shape = fit_body_shape(shape, x, rec.cameras, targets, fit_length=False).shape
        # the pose again, with the animal's shape (the paper refines after fitting, too)
        # and the wings' symmetry about the body (the paper's roll constraint) on it, for
        # the roll that the clicked hinges only roughly give
        fitted = registration_model(shape)
        final = replace(cfg.filter, iterations=cfg.init_refit_iterations, full_every=1)
        x = update(fitted, x, P0, lambda z: register(fitted, z, rec.cameras, targets,
                                                     cfg.register), final).x
    return x, shape


def _fit_wings(shape: FlyShape, frames: list, cams, cfg: TrackConfig) -> FlyShape | None:
    """The shape with its wings' chord profile fitted to tracked frames ``(pose,
    covariance, targets)``, or None when it does not explain the wing pixels better by
    ``cfg.fit_wings_min_gain``. The poses were fitted with the old outline, which they
    partly make up for (a wing turned about its span covers a wider or narrower chord):
    so the profile is fitted, the poses fitted again with it (a short update from each),
    the profile again from those, and the outcome compared with the old outline at its
    own poses."""
    poses = [f[0] for f in frames]
    targets = [f[2] for f in frames]
    first = fit_wing_profile(shape, poses, cams, targets)
    if not first.iou_after > first.iou_before:
        return None
    model = registration_model(first.shape)
    short = replace(cfg.filter, iterations=3, full_every=1)
    again = [update(model, x, P, lambda z, t=t: register(model, z, cams, t, cfg.register),
                    short).x for x, P, t in frames]
    second = fit_wing_profile(first.shape, again, cams, targets)
    if second.iou_after < first.iou_before + cfg.fit_wings_min_gain:
        return None
    return second.shape


def clicked_axis_turn(x: np.ndarray, shape: FlyShape, clicked: dict, max_deg: float) -> float:
    """The angle (deg) about the body y axis by which state x's body frame turns to give its
    head-tail line the pitch of the clicked head and tail (world points ``clicked["head"]``
    and ``["tail"]``): the pitch of the clicked line in the frame less the model's own. Only
    the pitch: the model is left-right symmetric, so its yaw and roll have no such bias. 0
    when it is more than ``max_deg`` (a click or a fit gone wrong)."""
    from scipy.spatial.transform import Rotation

    d_click = Rotation.from_quat(x[3:7]).inv().apply(
        np.asarray(clicked["head"], float) - np.asarray(clicked["tail"], float))
    d_model = shape.head_tip - shape.tail

    def pitch(v):
        return float(np.degrees(np.arctan2(-v[2], v[0])))

    beta = pitch(d_click) - pitch(d_model)
    return beta if abs(beta) <= max_deg else 0.0


def turn_body_frame(states: np.ndarray, shape: FlyShape, beta_deg: float,
                    covariances: np.ndarray | None = None):
    """States (N, 15) and shape in a body frame turned by ``beta_deg`` about its y axis,
    the model staying where it is in the world: the body's quaternion turned by beta, the
    outline (body, head, hinges) by -beta within the frame (``FlyShape.axis_pitch_deg``),
    each wing's quaternion by -beta before it so that it keeps its orientation in the
    world. Returns (states, shape) or, with ``covariances`` (N, 15, 15), (states, shape,
    covariances), these mapped by the same (linear) change of the quaternions."""
    from scipy.spatial.transform import Rotation

    turn = Rotation.from_rotvec([0.0, np.deg2rad(beta_deg), 0.0])
    out = np.array(states, float, copy=True)
    ok = np.all(np.isfinite(out), axis=1)
    out[ok, 3:7] = (Rotation.from_quat(out[ok, 3:7]) * turn).as_quat()
    for sl in WING_SLICES.values():
        out[ok, sl] = (turn.inv() * Rotation.from_quat(out[ok, sl])).as_quat()
    turned = replace(shape, axis_pitch_deg=shape.axis_pitch_deg - beta_deg)
    if covariances is None:
        return out, turned
    # each quaternion's change is a product with a constant one, linear in its components:
    # column i of its matrix is unit quaternion i so multiplied
    unit = Rotation.from_quat(np.eye(4))
    J = np.eye(15)
    J[3:7, 3:7] = (unit * turn).as_quat().T
    for sl in WING_SLICES.values():
        J[sl, sl] = (turn.inv() * unit).as_quat().T
    return out, turned, J @ np.asarray(covariances, float) @ J.T


def _chosen_start(costs: np.ndarray, n_views: int, two_view_margin: float | None) -> int:
    """Which of the starts' short fits goes on (the first is the prediction's): the lowest
    cost; in a frame ``n_views`` == 2 sees, the prediction unless another's cost is
    ``two_view_margin`` (a fraction) lower (TrackConfig.two_view_rival_margin)."""
    best = int(np.argmin(costs))
    if (two_view_margin is not None and best != 0 and n_views == 2
            and costs[best] > costs[0] * (1.0 - two_view_margin)):
        return 0
    return best


def _fit_cost(upd) -> float:
    """How badly an update's final state fits: mean residual (px), inf without edges."""
    n = len(upd.corr)
    return upd.residual_px if n and np.isfinite(upd.residual_px) else np.inf


def _rival_costs(fits, miss_px: float) -> np.ndarray:
    """How badly each of several fits of one frame fits: the mean residual (px) over the
    most edges any of them matched, an edge it did not match counting ``miss_px`` (a fit
    that lost its edges has a small mean residual over the few it kept)."""
    n = np.array([len(f.corr) for f in fits], float)
    ok = np.array([len(f.corr) > 0 and np.isfinite(f.residual_px) for f in fits])
    r = np.array([f.residual_px if k else 0.0 for f, k in zip(fits, ok, strict=True)])
    if not n.max() > 0:
        return np.full(len(fits), np.inf)
    return np.where(ok, missed_edges_cost(r, n, miss_px), np.inf)


def unusable_views(model: FlyModel, x: np.ndarray, cameras, targets) -> list[tuple[int, str]]:
    """Views of a frame that the fit could not use although the fly is in them: (camera
    index, why). The fly is in a view when its head, tail and wing tips at state x project
    inside the image; the view is unusable when it has no foreground at all (a blank, dark
    or corrupt frame, or a failed segmentation)."""
    if all(t is not None for t in targets):
        return []
    lm = model.landmarks(x)
    pts = np.stack([lm[n] for n in ("head", "tail", "left_tip", "right_tip")])
    out = []
    for c, (cam, t) in enumerate(zip(cameras, targets, strict=True)):
        inside = np.all(cam.depth(pts) > 0) and np.all(cam.in_image(cam.project(pts)))
        if inside and t is None:
            out.append((c, "no foreground where the fly projects (blank, dark or corrupt "
                           "frame?)"))
    return out


def _bounded_turn(prev: np.ndarray, x: np.ndarray, limit_deg: float) -> np.ndarray:
    """State x with its body's turn from state ``prev`` bounded to ``limit_deg`` (the
    rest of the turn left out, along the shortest path); the turn of a state so bounded is
    ``limit_deg`` to a rounding error, over it as often as under."""
    from scipy.spatial.transform import Rotation, Slerp

    turn = body_turn_deg(prev, x)
    if turn <= limit_deg:
        return x
    out = x.copy()
    pair = Rotation.from_quat(np.stack([prev[3:7], x[3:7]]))
    out[3:7] = Slerp([0.0, 1.0], pair)(limit_deg / turn).as_quat()
    return out


def _bound_two_views(model, upd, P_pred, prev: np.ndarray, limit_deg: float, n_cameras: int,
                     correspond, refine, fcfg):
    """In a frame only two views see, an update whose body turned faster than a fly can
    from state ``prev``, with the turn bounded to ``limit_deg``, the wings kept where the
    fit (or the search for a lost wing) put them, not fitted again from the prediction as
    :func:`_limit_body_rate` does (a wing found again would be lost again). With only two
    cameras the state so bounded is then fitted again from itself, the wings not moving the
    body, and bounded again; where a rig of more cameras has lost the fly from a view (its
    exit) it is not (README, "The body's bound in two views")."""
    upd.x = _bounded_turn(prev, upd.x, limit_deg)
    if n_cameras == 2:
        upd = update(model, upd.x, P_pred, correspond,
                     replace(fcfg, wings_inform_body=False), refine)
        upd.x = _bounded_turn(prev, upd.x, limit_deg)
    return upd


def _limit_body_rate(model, upd, x_pred, P_pred, prev: np.ndarray, dt: float, correspond,
                     refine, fcfg, max_rate_deg_s: float):
    """The update, or, when its body turned faster than a fly can from the previous frame,
    a fit whose wings do not move the body, from a prediction whose body turn is bounded;
    the body's turn then bounded in the result too. Returns it and whether it was slowed."""
    limit = max_rate_deg_s * dt
    if body_turn_deg(prev, upd.x) <= limit:
        return upd, False
    cand = update(model, _bounded_turn(prev, x_pred, limit), P_pred, correspond,
                  replace(fcfg, wings_inform_body=False), refine)
    cand.x = _bounded_turn(prev, cand.x, limit)
    return cand, True


def _freed_wing(P: np.ndarray, side: str, cfg: TrackConfig) -> np.ndarray:
    """Covariance P with wing ``side`` as uncertain as at the first frame and
    uncorrelated with the rest: a wing found again is fitted from where it was found, not
    held to the prediction that lost it."""
    out = P.copy()
    sl = WING_SLICES[side]
    out[sl, :] = 0.0
    out[:, sl] = 0.0
    out[sl, sl] = _initial_covariance(cfg)[sl, sl]
    return out


def _seen_too_little(model, x: np.ndarray, cams, cfg: TrackConfig) -> bool:
    """Whether a part (body, either wing) at state x is not whole in more than
    ``cfg.hold_body_views_cut`` views (:func:`flytrack.quality.views_cut`)."""
    if cfg.hold_body_views_cut is None:
        return False
    cut = views_cut(model, x, cams, cfg.register.border_px)
    return bool(seen_too_little(cut, cfg.hold_body_views_cut))


def _recover_wings(model, upd, x_pred, P_pred, cams, targets, correspond, refine, cfg):
    """The update with each lost wing searched for again (recover.py), which wings were
    lost, and the part masks of the returned state when they were made (else None).

    In a frame only two views see, with the whole fly in both (no part cut by an image's
    border), each of a lost wing's best hypotheses is fitted with the hypothesis as the
    wing's prediction and the first frame's uncertainty (:func:`_freed_wing`): held to the
    prediction that lost it, a fit from a hypothesis 60-90 deg away is pulled back there by
    the few edges two views give. Its fit is then compared counting an edge it matches that
    the tracker's fit did not as well as one a fit missed (``_rival_costs``: a wing fitted
    to nothing keeps few edges, and fits them well). Elsewhere (more views, or a part cut
    by a border, where a wing partly out of sight has a low precision without being lost)
    the hypotheses are fitted held to the prediction and compared by their mean residual
    (README, "A lost wing found again in two views"). Either way the fits do not let the
    wings move the body (a lost wing's edges are another object's), and a fit is taken
    where its silhouettes lie on the foreground clearly better and its edges fit no
    worse."""
    rc = cfg.recover
    masks = part_masks(model, upd.x, cams, targets)
    check = check_wings(masks, targets)
    lost = [s for s, p in check.precision.items() if np.isfinite(p) and p < rc.min_precision]
    if not lost:
        return upd, [], masks
    freed = (sum(t is not None for t in targets) == 2
             and not any(views_cut(model, upd.x, cams, cfg.register.border_px).values()))
    # a lost wing's edges are another object's: fit again without letting them move the body
    alone = replace(cfg.filter, wings_inform_body=False)
    upd = update(model, x_pred, P_pred, correspond, alone, refine)
    start, prior, P = upd.x.copy(), x_pred.copy(), P_pred
    short = replace(alone, iterations=rc.refine_iterations, full_every=1)
    for side in lost:
        check = check_wings(part_masks(model, start, cams, targets), targets)
        hyp = wing_hypotheses(start, side, rc)
        score = score_hypotheses(model, hyp, side, cams, targets, check)
        P_side = _freed_wing(P, side, cfg) if freed else P
        best = None
        for i in np.argsort(-score)[: rc.refine_best]:
            cand = (update(model, hyp[i], P_side, correspond, short, refine) if freed else
                    update(model, prior, P, correspond, short, refine, x_start=hyp[i]))
            if best is None or _fit_cost(cand) < _fit_cost(best):
                best = cand
        c_new = check_wings(part_masks(model, best.x, cams, targets), targets).precision[side]
        costs = (_rival_costs([upd, best], cfg.register.search_px) if freed
                 else [_fit_cost(upd), _fit_cost(best)])
        # a clear gain of overlap, and edges that fit no worse: else the tracker's fit stays
        if (c_new >= check.precision[side] + rc.min_gain
                and costs[1] <= rc.max_cost_ratio * costs[0]):
            start = best.x.copy()
            if freed:
                prior[WING_SLICES[side]] = best.x[WING_SLICES[side]]
                P = P_side
    if np.array_equal(start, upd.x):
        return upd, lost, None
    return update(model, prior, P, correspond, alone, refine, x_start=start), lost, None


def target_store(cfg: TrackConfig) -> TargetStore | None:
    """A store for one track's targets as ``cfg.targets_memory_mb`` asks (None: none)."""
    return TargetStore(cfg.targets_memory_mb * 2**20) if cfg.targets_memory_mb > 0 else None


def _auto_start(rec: Recording, frames: range, shape: FlyShape | None, cfg: TrackConfig,
                segs) -> tuple[int, np.ndarray, FlyShape]:
    """The first frame of ``frames`` (tried every ``auto_start_every``) whose pose the
    masks alone give (:func:`initial_state`): (frame, state, shape); the first frame's error
    when none does. ``segs``: unused segmenters, copied here."""
    tries = list(frames[:: cfg.auto_start_every][: cfg.auto_start_tries])
    first_error = None
    for k, targets in segmented_frames(rec, tries, copy.deepcopy(segs), cfg.register,
                                       read_workers=0):
        try:
            x, shape_k = initial_state(rec, targets, shape, cfg)
        except RecordingError as exc:
            first_error = first_error or exc
            continue
        return int(k), x, shape_k
    raise RecordingError(f"{first_error} (tried frames {tries[0]} to {tries[-1]})")


def _track_both_ways(rec, frames: range, k0: int, x0, shape, prior, cfg, progress, segs,
                     store) -> TrackResult:
    """``frames`` tracked forward from frame k0 (pose x0) and backward from it to the
    first, as one result (before the repair and the wings' turn-over)."""
    inner = cfg.one_pass()
    fwd = track_recording(rec, frames=range(k0, frames.stop), prior=prior,
                          config=replace(inner, fit_wings=cfg.fit_wings), shape=shape,
                          initial=x0, progress=progress, segmenters=segs, store=store)
    rows = frame_rows(fwd)
    if fwd.message:  # a corrupt frame: what was tracked so far
        return fwd
    back = track_recording(rec, frames=range(k0, frames.start - 1, -1), prior=prior,
                           config=inner, shape=fwd.shape, initial=x0, progress=progress,
                           segmenters=segs, store=store)
    rows.update({f: row for f, row in frame_rows(back).items() if f < k0})
    return merge_results(fwd, rows, message=back.message, started_at=int(k0))


def track_recording(rec: Recording, *, frames: range | None = None,
                    prior: MotionDatabase | None = None, config: TrackConfig | None = None,
                    shape: FlyShape | None = None, initial: np.ndarray | None = None,
                    anchors: dict[int, np.ndarray] | None = None,
                    stop=None, progress=None, segmenters=None,
                    lead: tuple | None = None, store: TargetStore | None = None
                    ) -> TrackResult:
    """Track a recording; ``initial`` (15,) overrides the init points when given.

    ``lead`` (states (h, 15), covariance (15, 15), frames predicted in a row at its end):
    the tracked frames just before the first, for a pass that goes on from them (their
    motion predicts the first frame); not part of the result.

    ``segmenters``: unused segmenters of the recording (segment.make_segmenters) to start
    from, copied (their backgrounds not estimated again); made here when not given.
    ``store``: the frames' targets as a pass of the same track segmented them
    (pipeline.TargetStore), taken from there and added to; made here when not given.

    ``anchors`` (frame -> state): frames whose pose is given (a user's keyframes): the pose
    is kept as given, not fitted, and the filter goes on from it. ``frames`` may run
    backwards (a range with a negative step). ``stop(k, x, status)``, called after each
    frame k with its state and status, ends the tracking there when it returns True.

    An exception while tracking (a corrupt frame) ends the tracking early: the frames done
    so far are returned with ``message`` saying why.
    """
    cfg = config or TrackConfig()
    frames = frames if frames is not None else range(rec.first_frame, rec.n_frames)
    forward = getattr(frames, "step", 1) > 0
    rules = tracking_rules(cfg.quality)  # parts cut by the border: flagged in _finish
    pristine = segmenters if segmenters is not None else make_segmenters(rec, cfg.segment)
    store = store if store is not None else target_store(cfg)
    # the start sought in the masks, unless the pose is given or the pass goes on from
    # frames tracked before (``lead``: the repair's pass after a first pass that stopped)
    if (initial is None and lead is None and not anchors and forward and len(frames) > 1
            and (rec.init_points is None or cfg.auto_init)):
        k0, initial, shape = _auto_start(rec, frames, shape, cfg, pristine)
        if k0 != frames[0]:
            result = _track_both_ways(rec, frames, k0, initial, shape, prior, cfg, progress,
                                      pristine, store)
            return _finish(rec, result, frames, prior, cfg, progress, pristine, store)
    if (stop is None and forward and not anchors and cfg.repair.enabled
            and cfg.repair.stop_after):
        # a lost fly is not tracked on: the repair searches for it from there (_finish)
        stop = lost_run_stop(cfg.repair.stop_after)
    if prior is not None:
        prior.reset()
    own_beats = (OwnWingbeats(rec.fps, m=prior.m)
                 if prior is not None and cfg.own_wingbeats else None)
    segs = copy.deepcopy(pristine)
    cams = rec.cameras
    n_cam = len(cams)
    dt = 1.0 / rec.fps
    Q = process_noise(cfg.filter, dt)
    states, covs, res, ncorr, ious, status, iters, used = [], [], [], [], [], [], [], []
    view_notes = []
    # "segment" runs in its own thread, alongside the rest: "wait" is the tracker's wait for
    # frames read and segmented
    timing = {"wait": 0.0, "predict": 0.0, "register+update": 0.0, "quality": 0.0,
              "segment": 0.0}
    # the frames the wings' outline is fitted to (pose, covariance, targets), until it is
    wing_frames = [] if cfg.fit_wings and anchors is None and lead is None else None
    model = None
    P = None
    # the clicked head and tail (the first frame's), when the track starts from them
    axis_from_clicks = (cfg.click_axis_max_deg is not None and initial is None
                        and lead is None and not anchors and forward
                        and rec.init_points is not None and not cfg.auto_init)
    clicked = (triangulate_init_points(rec.cameras, rec.init_points,
                                       source=f"{rec.path} init points")
               if axis_from_clicks else None)
    if lead is not None:
        states = [np.asarray(x, float) for x in lead[0]]
        P = np.asarray(lead[1], float)
        shape = shape or FlyShape()
        model = registration_model(shape)
    n_lead = len(states)
    run_predicted = 0 if lead is None else int(lead[2])
    hist_start = 0  # states from here on are the motion the prediction extrapolates
    message = ""
    done = []

    evidence = []

    def keep(k, x, P, rpx, nc, iou, st, it, prior_used, ev):
        for out, v in ((states, x), (covs, P), (res, rpx), (ncorr, nc), (ious, iou),
                       (status, st), (iters, it), (used, prior_used), (done, k),
                       (evidence, ev)):
            out.append(v)
        if progress is not None:
            progress(1)

    t_wait = time.perf_counter()
    try:
        for k, targets in segmented_frames(rec, frames, segs, cfg.register, timing=timing,
                                           read_workers=cfg.read_workers,
                                           process=cfg.segment_process, store=store):
            t1 = time.perf_counter()
            timing["wait"] += t1 - t_wait
            prior_used = False
            if anchors is not None and k in anchors:
                if model is None:
                    shape = shape or FlyShape()
                    model = registration_model(shape)
                x = np.asarray(anchors[k], float)
                P = _initial_covariance(cfg)
                run_predicted = 0
                # the motion before a pose set by hand is not this pose's motion
                hist_start = len(states)
                if prior is not None:
                    prior.reset()
                ev, corr, masks, rpx = state_evidence(model, x, None, dt, cams, targets,
                                                      cfg.register)
                keep(k, x, P, rpx, corr.per_camera(n_cam), silhouette_iou(masks, targets),
                     "ok", 0, False, ev)
                t_wait = time.perf_counter()
                continue
            if model is None:
                if initial is not None:
                    x_pred, shape = np.asarray(initial, float), shape or FlyShape()
                else:
                    x_pred, shape = initial_state(rec, targets, shape, cfg)
                model = registration_model(shape)
                P_pred = _initial_covariance(cfg)
            else:
                since = states[hist_start:]
                hist = np.array(since[-(prior.m if prior is not None else 2):])
                own = own_beats.predict(since) if own_beats is not None else None
                if own is not None:
                    x_pred, prior_used = own, True
                elif prior is not None and len(hist) >= prior.m:
                    x_pred, prior_used = prior.predict(hist)
                elif len(since) >= 2:
                    x_pred = constant_velocity(since[-2], since[-1])
                else:
                    x_pred = since[-1]
                P_pred = P + Q
                if _seen_too_little(model, x_pred, cams, cfg):
                    x_pred = x_pred.copy()
                    x_pred[3:7] = since[-1][3:7]  # the body's orientation held
            t2 = time.perf_counter()
            timing["predict"] += t2 - t1

            def correspond(x, targets=targets, model=model):
                return register(model, x, cams, targets, cfg.register)

            def refine(x, corr, targets=targets, model=model):
                if cfg.refine_by_search:  # every point searched again, nothing re-rendered
                    return research(model, x, cams, targets, corr, cfg.register)
                return register(model, x, cams, targets, cfg.register, reuse_wings=corr)

            first = not states
            # the first frame, and the one after a keyframe (its prediction has no motion),
            # fitted longer
            after_key = anchors is not None and done and done[-1] in anchors
            fcfg = cfg.filter if not (first or after_key) else replace(
                cfg.filter, iterations=cfg.init_iterations, full_every=1)
            cv = constant_velocity(since[-2], since[-1]) if prior_used else None
            n_views = sum(t is not None for t in targets)  # the views that see the fly
            starts = [x_pred]
            if cv is not None and wing_turn_deg(cv, x_pred) > cfg.hypothesis_deg:
                starts.append(cv)  # the database and constant velocity disagree
            if cfg.hold_deg is not None and not first:
                # the wings where they were: at a stroke reversal, where a prediction that
                # carries them on overshoots
                hold = x_pred.copy()
                hold[7:15] = since[-1][7:15]
                if wing_turn_deg(hold, x_pred) > cfg.hold_deg:
                    starts.append(hold)
            if len(starts) > 1:
                # a short fit from each, then the better one goes on (a slow drift does not
                # show in one fit's residual)
                short = replace(fcfg, iterations=cfg.hypothesis_iterations)
                fits = [update(model, x0, P_pred, correspond, short, refine) for x0 in starts]
                best = _chosen_start(_rival_costs(fits, cfg.register.search_px), n_views,
                                     cfg.two_view_rival_margin)
                rest = replace(fcfg, iterations=max(fcfg.iterations - short.iterations, 1))
                upd = update(model, starts[best], P_pred, correspond, rest, refine,
                             x_start=fits[best].x)
            else:
                upd = update(model, x_pred, P_pred, correspond, fcfg, refine)
            masks = None  # the final state's part masks, once rendered
            bounded = False  # the body's turn bounded in two views (not bounded again)
            if not first and cfg.recover.enabled and len(upd.corr):
                upd, _, masks = _recover_wings(model, upd, x_pred, P_pred, cams, targets,
                                               correspond, refine, cfg)
                if (n_views == 2 and cfg.max_body_rate_deg_s is not None
                        and body_turn_deg(states[-1], upd.x) > cfg.max_body_rate_deg_s * dt):
                    upd = _bound_two_views(model, upd, P_pred, states[-1],
                                           cfg.max_body_rate_deg_s * dt, n_cam, correspond,
                                           refine, fcfg)
                    masks, bounded = None, True
            t3 = time.perf_counter()
            timing["register+update"] += t3 - t2
            nc = upd.corr.per_camera(n_cam)
            if len(upd.corr) < cfg.filter.min_correspondences or (nc > 0).sum() < 2:
                x, P = x_pred, P_pred
                run_predicted += 1
                st = "lost" if run_predicted > cfg.max_predicted else "predicted"
                iou = np.full(n_cam, np.nan)
                rpx = float("nan")
                ev = dict.fromkeys(EVIDENCE, np.nan)
            else:
                if not first and cfg.max_body_rate_deg_s is not None and not bounded:
                    # (bounded in two views, the body's turn is the limit to a rounding
                    # error, over it in about half such frames: not fitted again)
                    upd, slowed = _limit_body_rate(model, upd, x_pred, P_pred, states[-1], dt,
                                                   correspond, refine, fcfg,
                                                   cfg.max_body_rate_deg_s)
                    if slowed:
                        masks = None
                x, P = upd.x, upd.P
                run_predicted = 0
                if masks is None:
                    masks = part_masks(model, x, cams, targets)
                iou = silhouette_iou(masks, targets)
                rpx = upd.residual_px
                ev = frame_evidence(x, states[-1] if len(states) > hist_start else None, dt,
                                    targets, masks, upd.corr,
                                    cfg.register.max_points_per_group,
                                    views_cut(model, x, cams, cfg.register.border_px))
                st = "fitted"  # ok or poor_fit: part_statuses decides from the evidence
            for c, why in unusable_views(model, x, cams, targets):
                view_notes.append({"camera": rec.camera_names[c], "frame": int(k), "why": why})
            timing["quality"] += time.perf_counter() - t3
            keep(k, x, P, rpx, nc, iou, st, upd.iterations, prior_used, ev)
            # the frame judged as the track will judge it, where something asks
            judged = (frame_status(ev, st, rules)
                      if stop is not None or wing_frames is not None else None)
            if (wing_frames is not None and judged == "ok"
                    and len(states) % cfg.fit_wings_stride == 0):
                wing_frames.append((x.copy(), P.copy(), targets))
                if len(wing_frames) >= cfg.fit_wings_frames:
                    t4 = time.perf_counter()
                    fitted = _fit_wings(shape, wing_frames, cams, cfg)
                    if fitted is not None:
                        shape = fitted
                        model = registration_model(shape)
                    wing_frames = None
                    timing["wing fit"] = time.perf_counter() - t4
            if stop is not None and stop(k, x, judged):
                break
            t_wait = time.perf_counter()
    except RecordingError as exc:
        if not done:
            raise
        message = f"stopped after frame {done[-1]}: {exc}"
    ev = {n: np.array([e[n] for e in evidence], float) for n in EVIDENCE}
    flags = part_statuses(ev, status, rules)
    for i, k in enumerate(done):
        if anchors is not None and k in anchors:  # a pose set by hand is ok as set
            for c in ("status", *PART_STATUS_COLUMNS):
                flags[c][i] = "ok"
    status = flags.pop("status")
    result = TrackResult(
        frames=np.asarray(done, int), fps=rec.fps,
        state=np.asarray(states[n_lead:]).reshape(-1, 15),
        covariance=np.asarray(covs).reshape(-1, 15, 15),
        residual_px=np.asarray(res, float), correspondences=np.asarray(ncorr).reshape(-1, n_cam),
        iou=np.asarray(ious).reshape(-1, n_cam), status=status, iterations=np.asarray(iters),
        used_prior=np.asarray(used, bool), shape=shape if shape is not None else FlyShape(),
        camera_names=rec.camera_names, timing=timing, message=message, view_notes=view_notes,
        part_status=flags, evidence=ev,
        clicked=None if clicked is None or not done else {
            "frame": int(done[0]), "head": clicked["head"], "tail": clicked["tail"]},
    )
    if anchors:  # keyframes.py turns the wings over once all its passes are in
        return result
    return _finish(rec, result, frames, prior, cfg, progress, pristine, store)


def _finish(rec, result: TrackResult, frames, prior, cfg: TrackConfig, progress, segs,
            store=None) -> TrackResult:
    """A forward track's flagged runs repaired (repair.py), its wings' turn-over about
    the span resolved (wingflip.py) and its parts cut by the border flagged."""
    if getattr(frames, "step", 1) < 0:
        return result
    clicked = result.clicked  # the first pass's, whatever the passes below keep
    if cfg.repair.enabled and not result.message and result.n > 1:
        from .repair import repair_track

        result, found = repair_track(rec, result, prior=prior, config=cfg, progress=progress,
                                     segmenters=segs, until=frames[-1], store=store)
        result.found_again = found
    back_first = {}  # the backward pass's first frame -> its state (_wings_both_ways)
    if cfg.both_ways and not result.message and result.n > 2:
        t0 = time.perf_counter()
        result = _wings_both_ways(rec, result, prior, cfg, segs, progress, back_first,
                                  store=store)
        result.timing["both ways"] = time.perf_counter() - t0
    if not result.message:  # (when it is off, it says no frame was changed)
        t0 = time.perf_counter()
        result = search_span_rotations(rec, result, segs, filter_cfg=cfg.filter,
                                       register_cfg=cfg.register, cfg=cfg.span_search,
                                       read_workers=cfg.read_workers,
                                       process=cfg.segment_process,
                                       rules=tracking_rules(cfg.quality), store=store)
        if cfg.span_search.enabled:
            result.timing["span search"] = time.perf_counter() - t0
    result = with_cut_flagged(flip_result(result, cfg.flip), cfg.quality)
    if clicked is None or cfg.click_axis_max_deg is None:
        return result
    # the clicked frame's body as the backward pass found it, where it reached it: come
    # from the frames after, it has settled, where the first pass's first frames are
    # only as good as the fit from the clicks (on a take-off, up to 15 deg off)
    rows = {int(f): i for i, f in enumerate(result.frames)}
    k0 = clicked["frame"]
    x0 = back_first.get(k0, result.state[rows[k0]] if k0 in rows else None)
    if x0 is None:
        return result
    beta = clicked_axis_turn(x0, result.shape, clicked, cfg.click_axis_max_deg)
    return with_clicked_axis(result, beta)


def with_clicked_axis(result: TrackResult, beta_deg: float) -> TrackResult:
    """The finished track in a body frame turned by ``beta_deg`` about its y axis
    (:func:`turn_body_frame`), to the clicked axis: the tracker fits in the model's own
    frame throughout (its motion database and thresholds are the model's), and the result
    is turned once."""
    if not beta_deg:
        return result
    state, shape, cov = turn_body_frame(result.state, result.shape, beta_deg,
                                        result.covariance)
    return replace(result, state=state, shape=shape, covariance=cov)


def with_cut_flagged(result: TrackResult, qcfg: QualityConfig) -> TrackResult:
    """The track with each part that is not whole in too many images flagged
    (quality.flag_cut), as its result says; its passes judged such parts on their fit."""
    rows = {int(f): i for i, f in enumerate(result.frames)}
    keep = [rows[int(k)] for k in result.keyframes if int(k) in rows]
    parts, status = flag_cut(result.evidence, result.part_status, result.status, qcfg, keep)
    return replace(result, part_status=parts, status=status)


def _bodies_agree(a: np.ndarray, b: np.ndarray, cfg: TrackConfig, length: float) -> bool:
    """Whether two states' bodies agree as the two ways' choice asks (turn and place)."""
    return (body_turn_deg(a, b) <= cfg.both_ways_body_deg
            and np.linalg.norm(a[:3] - b[:3]) <= cfg.both_ways_body_bl * length)


def _backward_pass(rec, result: TrackResult, last: int, prior, cfg: TrackConfig, segs,
                   length: float, progress=None, store=None) -> TrackResult:
    """The recording tracked backwards from row ``last`` of the track to its first frame, in
    frame order. Where the pass's frames have been flagged, and their bodies unlike the
    track's ``ok`` ones, for ``both_ways_restart`` frames in a row (it lost the fly, and
    none of its frames there could be chosen), it starts again from the track's pose at
    the next frame."""
    rows = {int(f): i for i, f in enumerate(result.frames)}
    k_first = int(result.frames[0])
    rev = None if prior is None else prior.reversed()
    pieces = {}  # frame -> (piece, row)
    start = last
    while True:
        k_start = int(result.frames[start])
        run = [0]

        def lost(k, x, status, run=run):
            i = rows.get(int(k))
            gone = (i is not None and status != "ok" and result.status[i] == "ok"
                    and not _bodies_agree(x, result.state[i], cfg, length))
            run[0] = run[0] + 1 if gone else 0
            return run[0] >= cfg.both_ways_restart

        part = track_recording(rec, frames=range(k_start, k_first - 1, -1), prior=rev,
                               config=cfg.one_pass(), shape=result.shape,
                               initial=result.state[start], segmenters=segs,
                               progress=progress, stop=lost if cfg.both_ways_restart else None,
                               store=store)
        if not part.n:
            break
        pieces.update(frame_rows(part))
        nxt = rows.get(int(part.frames[-1]) - 1)  # None past the first frame
        if part.message or nxt is None:
            break
        start = nxt
    return merge_results(part, pieces) if pieces else part


def _wings_both_ways(rec, result: TrackResult, prior, cfg: TrackConfig, segs, progress=None,
                     first: dict | None = None, store=None) -> TrackResult:
    """Each wing of the track taken, frame by frame, from a second pass that tracks the
    recording backwards from the end of its last run of ``ok`` frames, where that pass's
    frame is ``ok``, its body agrees with the track's and its wing fits the images better
    (``overlap`` of :func:`flytrack.recover.check_wings`).

    A wing's rotation about its span is the angle silhouettes settle least, and the
    tracker carries a wrong one through a half-stroke: entered at a stroke reversal, it
    lasts until the next. Tracked backwards (predicted by the motion database played
    backwards), the same half-stroke is entered from its other reversal, so the two passes'
    wrong half-strokes seldom coincide, and where they differ the images can choose
    (README). Before that, the track's first frames that only two views see are taken
    whole from that pass where it fits them better (:func:`_start_from_back`), and so are
    the runs where the two passes' bodies part (:func:`_runs_from_back`). ``first``, a
    dict, is given the backward pass's lowest frame -> its state."""
    # from the end of the last run of ok frames long enough to trust (an ok frame or two
    # among flagged ones, where the fly leaves the views, is a poor start)
    runs = finite_runs(np.array([st == "ok" for st in result.status]))
    if not runs:
        return result
    long = [(a, b) for a, b in runs if b - a >= _start_run(cfg, result.fps)]
    last = int((long or runs)[-1][1]) - 1
    if last == 0:
        return result
    length = result.shape.head_tip[0] - result.shape.tail[0]
    back = _backward_pass(rec, result, last, prior, cfg, segs, length, progress, store)
    # in frame order, its own wings' turn-over resolved (a turned-over wing's silhouettes
    # are the same: the images could not choose between the two)
    back = flip_result(back, cfg.flip)
    if first is not None and back.n and back.status[0] not in ("predicted", "lost"):
        first[int(back.frames[0])] = back.state[0].copy()  # its lowest frame (frame order)
    result = _start_from_back(result, back, cfg, length)
    result = _runs_from_back(result, back, cfg, length)
    row = {int(f): i for i, f in enumerate(back.frames)}
    cands = []
    for i, k in enumerate(result.frames):
        j = row.get(int(k))
        if (j is None or back.status[j] != "ok" or result.status[i] in ("predicted", "lost")
                or not _bodies_agree(result.state[i], back.state[j], cfg, length)):
            continue
        sides = [s for s in WING_SIDES if back.part_status[f"{s}_status"][j] == "ok"
                 and np.any(result.state[i, WING_SLICES[s]] != back.state[j, WING_SLICES[s]])]
        if sides:
            cands.append((int(k), i, j, sides))
    if not cands:
        return result
    state = result.state.copy()
    parts = {c: list(v) for c, v in result.part_status.items()}
    status = list(result.status)
    model = registration_model(result.shape)
    cams = rec.cameras
    by_frame = {k: (i, j, sides) for k, i, j, sides in cands}
    for k, targets in segmented_frames(rec, sorted(by_frame), copy.deepcopy(segs), cfg.register,
                                       read_workers=cfg.read_workers,
                                       process=cfg.segment_process, store=store):
        i, j, sides = by_frame[int(k)]
        mine, theirs = (check_wings(part_masks(model, x, cams, targets), targets).overlap
                        for x in (result.state[i], back.state[j]))
        for s in sides:
            if theirs[s] > mine[s] or (np.isnan(mine[s]) and np.isfinite(theirs[s])):
                state[i, WING_SLICES[s]] = back.state[j, WING_SLICES[s]]
                parts[f"{s}_status"][i] = "ok"
        if all(parts[c][i] == "ok" for c in PART_STATUS_COLUMNS):
            status[i] = "ok"  # the frame is ok when all three parts are (quality.py)
    return replace(result, state=state, part_status=parts, status=status)


def _start_from_back(result: TrackResult, back: TrackResult, cfg: TrackConfig,
                     length: float) -> TrackResult:
    """The track's first frames, up to the first that is ``ok`` with a body the backward
    pass's agrees with (``_bodies_agree``), each that only two views see taken whole from
    the backward pass where that fits its images better (:func:`frame_rank`).

    The first pass starts from the fit to the clicks (or the automatic start). Seen by two
    views, the body's roll is the angle that fit settles least (on a take-off, 20-30 deg
    off), and the first pass takes some ten frames to settle it; the backward pass arrives
    there settled, so until the two agree the images choose between the two whole poses
    (a wing of one on the body of the other fits neither). Seen by three, the fit to the
    clicks is the better start: its wings are the clicked ones (README, "The first frames
    in two views")."""
    row = {int(f): j for j, f in enumerate(back.frames)}
    rows = frame_rows(result)
    taken = 0
    for i, k in enumerate(result.frames):
        j = row.get(int(k))
        if j is None or (result.status[i] == "ok"
                         and _bodies_agree(result.state[i], back.state[j], cfg, length)):
            break
        two = np.count_nonzero(result.correspondences[i] > 0) <= 2
        if two and frame_rank(back, j) < frame_rank(result, i):
            rows[int(k)] = (back, j)
            taken += 1
    return merge_results(result, rows) if taken else result


def _start_run(cfg: TrackConfig, fps: float) -> int:
    """Frames in a row ``ok`` from whose end the backward pass starts."""
    return max(3, int(round(cfg.both_ways_start_ms * 1e-3 * fps)))


def _runs_from_back(result: TrackResult, back: TrackResult, cfg: TrackConfig,
                    length: float) -> TrackResult:
    """Each run of frames between two where the track is ``ok`` and the two passes' bodies
    agree (``_bodies_agree``), with a frame in it where they disagree, taken whole from the
    backward pass where it has at most half as many flagged parts over the run
    (:func:`frame_rank`) as the track, and no more in any frame.

    At a wing lost through a stroke reversal the forward pass's body is dragged with it (on
    a real flight at 3000 frames/s, roll 10-22 deg off for half a wingbeat), and its wings
    then cannot be taken one by one from the backward pass, whose body disagrees; entered
    from the other side, that pass often tracks the same frames well. The run is judged as
    a whole, as the repair's passes are: frame by frame, the better-looking of two would
    often be a wrong frame that happens to look right. A pass flagged where the track is
    not is not taken, however few its flags in all: there, it had lost the fly and the
    track had not (measured on another flight at that rate). Nor is one that is only a
    little better: where the fly leaves the views, both passes are flagged and a margin of
    one flagged part (5 against 4) took a worse run. A run at either end of the two
    passes' common frames (the first frames are ``_start_from_back``'s) is left as it is."""
    row = {int(f): j for j, f in enumerate(back.frames)}
    n = result.n
    both = np.zeros(n, bool)  # both passes fitted the frame
    agree = np.zeros(n, bool)  # and their bodies agree
    for i, k in enumerate(result.frames):
        j = row.get(int(k))
        if (j is None or result.status[i] in ("predicted", "lost")
                or back.status[j] in ("predicted", "lost")):
            continue
        both[i] = True
        agree[i] = _bodies_agree(result.state[i], back.state[j], cfg, length)
    anchor = agree & np.array([st == "ok" for st in result.status], bool)
    rows = frame_rows(result)
    taken = False
    for a, b in finite_runs(~anchor):
        if (a == 0 or b >= n or not np.all(both[a:b]) or np.all(agree[a:b])
                or np.any(np.diff(result.frames[a - 1:b + 1]) != 1)):
            continue  # not between two anchors, or nothing there to choose
        js = [row[int(k)] for k in result.frames[a:b]]
        mine = np.array([frame_rank(result, i)[0] for i in range(a, b)])
        theirs = np.array([frame_rank(back, j)[0] for j in js])
        if np.all(theirs <= mine) and mine.sum() > 0 and 2 * theirs.sum() <= mine.sum():
            rows.update({int(k): (back, j) for k, j in zip(result.frames[a:b], js, strict=True)})
            taken = True
    return merge_results(result, rows) if taken else result


def frame_rank(result: TrackResult, i: int) -> tuple[int, float]:
    """How badly frame i of a result fits its images, for choosing between two results of
    the same frame (lower is better): parts flagged (a frame without a fit: 4), then the
    edge residual (px) inflated by the silhouettes' missing overlap."""
    st = result.status[i]
    if st in ("predicted", "lost"):
        return 4, np.inf
    flagged = sum(result.part_status[c][i] != "ok" for c in PART_STATUS_COLUMNS)
    iou = result.iou[i]
    m = float(np.mean(iou[np.isfinite(iou)])) if np.any(np.isfinite(iou)) else 0.0
    r = result.residual_px[i]
    return int(flagged), float((r if np.isfinite(r) else 1e3) / max(m, 0.05))


def frame_rows(result: TrackResult) -> dict[int, tuple[TrackResult, int]]:
    """Every frame of a result as frame -> (result, row): what :func:`merge_results` takes."""
    return {int(f): (result, i) for i, f in enumerate(result.frames)}


def merge_results(base: TrackResult, rows: dict[int, tuple[TrackResult, int]],
                  **changes) -> TrackResult:
    """One result over the frames of ``rows`` (frame -> (result, row)), in frame order,
    each frame's values from its chosen result; ``changes`` override fields of ``base``."""
    order = sorted(rows)
    pick = [rows[f] for f in order]

    def stack(name):
        return np.asarray([getattr(r, name)[i] for r, i in pick])

    parts = {c: [r.part_status[c][i] for r, i in pick] for c in PART_STATUS_COLUMNS}
    evidence = {n: np.array([r.evidence[n][i] for r, i in pick]) for n in EVIDENCE}
    notes = []
    for r in {id(r): r for r, _ in pick}.values():
        notes += [n for n in r.view_notes if n not in notes and n["frame"] in rows]
    fields = dict(frames=np.asarray(order, int), state=stack("state"),
                  covariance=stack("covariance"), residual_px=stack("residual_px"),
                  correspondences=stack("correspondences"), iou=stack("iou"),
                  status=[r.status[i] for r, i in pick], iterations=stack("iterations"),
                  used_prior=stack("used_prior"), view_notes=notes, part_status=parts,
                  evidence=evidence)
    fields.update(changes)
    return replace(base, **fields)
