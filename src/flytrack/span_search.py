"""Each wing's rotation about its span searched again once the track is done.

The rotation about the span is the angle a wing's silhouette edges settle least. Seen in
two or three views, a flat wing turned 40-60 deg about its span from the truth is a local
minimum of the edge residual: fitted again from where it is, for any number of
iterations, it stays there; fitted from the wing turned back, it settles at the truth,
and its own edges fit it better (a lower mean residual) than the wrong minimum's. The
whole fit's residual does not tell the two apart: the body's edges, many more and fitted
alike in both, hide the wing's difference (measured: README, "Where the angle of attack
was wrong, and the search about the span").

So in a finished track, each fitted frame is registered once more, and each wing whose
own edges fit worse than ``ratio`` times the median of every fitted frame's wing residuals
(the track's own level: blur, the fly's size and how unlike the model it is set it; 1:
the worse half) is fitted from where it is, and from it turned about its span by each of
``offsets_deg`` (60 and 120 deg either way: a wing the fit left 100-140 deg off, partly
turned over, is out of reach of a turn by 60, and a turn by 180 is the turn-over that
wingflip.py resolves), the rest of the pose held to the track's by the process noise of one
frame. A turned fit replaces the track's pose where its wing's edges fit ``gain`` (a
fraction) better than the refit's, with at least half as many of them (a wing that hides
its edges behind the body fits the few it keeps well), and neither wing's span has moved
more than ``max_span_move_deg``: the fit moves the other wing too, which nothing judges (on
a real flight at 3000 frames/s it moved it 48-82 deg, to another pose), and where it moves
it little it fits it better (taking the turned wing alone was worse on the take-offs). The
wings so changed are searched again from their new pose, up to ``rounds`` searches in all:
a wing further off than one offset gets there in two.

Two views see a wing whose span lies close to the plane through its hinge and their two
cameras along the same image lines in both: a turn of the span within that plane moves
its silhouettes only along those lines, so its edges fit a wrong stroke about as well as
the right one (a two-camera rig, or a fly that has left a view). Such a wing is searched
whatever its residual, first turned in that plane by each of ``plane_offsets_deg``, a
turned fit taken where the model's silhouettes overlap the foreground better by
``plane_gain`` (IoU); then about its span as above.

In a frame two views see, each wing is also fitted again from where the wingbeats before
and after had it (wingbeat.py), where those agree with each other and not with the track: a
fit taken where the model's silhouettes overlap the foreground better by
``wingbeat_gain`` (IoU) and its wing's edges fit no worse, an edge one fit did not match
counting ``wingbeat_miss_px``; then it is searched about its span as above.

Done once the track is whole (after the two passes' choice, before the turn-over about the
span is resolved, which is blind to this: a turn of 180 deg leaves the silhouette), a
frame's change does not feed the next frame's prediction. A frame it changed is judged
again at its new pose, as the tracker judges its fits (evidence, residual, overlap,
statuses; its covariance stays the pass's). The frames'
searches are independent, so they run in ``workers`` forked processes where that is
possible (Linux, the main thread, not a daemonic batch worker); the frames are still read
and segmented here, in order, so the result is the same either way.
"""

from __future__ import annotations

import copy
import multiprocessing
import sys
import threading
from dataclasses import dataclass, replace

import numpy as np

from .filter import FilterConfig, mean_residual_px, missed_edges_cost, process_noise, update
from .model import WING_SIDES, WING_SLICES, FlyModel, wing_spans
from .quality import seen_too_little, views_cut
from .recover import mean_iou, part_masks, silhouette_iou
from .register import GROUP_INDEX, RegisterConfig, register
from .wingbeat import wingbeat_starts
from .wingflip import turn_about_span

__all__ = ["SpanSearchConfig", "frame_measures", "judged_again", "part_residual_px",
           "search_frame", "search_span_rotations", "span_move_deg", "turned_about_span",
           "turned_in_plane", "two_view_axis"]


#: a turn about the span further than this (deg) is a far one (SpanSearchConfig.far_gain)
FAR_DEG = 90.0


@dataclass(frozen=True)
class SpanSearchConfig:
    """Options of :func:`search_span_rotations`."""

    enabled: bool = True
    offsets_deg: tuple[float, ...] = (-120.0, -60.0, 60.0, 120.0)
    ratio: float = 1.0
    gain: float = 0.1
    #: a turn of more than 90 deg is taken where its wing's edges fit ``far_gain`` better
    #: (a start so far from the fit finds a wrong minimum more often), and tried only on a
    #: wing whole in all views but ``far_max_views_cut`` (None: every wing)
    far_gain: float = 0.2
    far_max_views_cut: int | None = 1
    iterations: int = 5
    #: a turned fit where either wing's span has moved further than this (deg) from where
    #: the track had it is not taken: the search is about the span, and a fit that moved
    #: a span far settled in another pose, judged by the turned wing's edges alone (None:
    #: any)
    max_span_move_deg: float | None = 30.0
    #: processes fitting the frames (each frame's search is independent of the others';
    #: 0 or 1: in the caller's; the results are the same either way)
    workers: int = 2
    #: searches in all: the wings a search changed are searched again from where it put
    #: them (a wing further off than one offset needs two), until none changes
    rounds: int = 3
    #: a wing whose edges are in two views only, its span within ``plane_deg`` of the
    #: plane through its hinge and those two cameras, is searched whatever its residual,
    #: also turned by each of ``plane_offsets_deg`` about that plane's normal: within the
    #: plane the two views' silhouettes lie along the same image lines and show where the
    #: span points only by their length (() or a plane_deg of 0: not)
    plane_offsets_deg: tuple[float, ...] = (-60.0, -40.0, -20.0, 20.0, 40.0, 60.0)
    plane_deg: float = 30.0
    #: by how much (IoU) the turned fit's silhouettes must overlap the foreground better
    plane_gain: float = 0.01
    #: edges a view needs of a wing to count as seeing it
    plane_min_edges: int = 5
    #: in a frame two views see (a two-camera rig, or a fly out of a view), each wing also
    #: fitted again from where it was one wingbeat before and one after (wingbeat.py),
    #: where those agree and point its span more than ``wingbeat_deg`` away; a fit
    #: taken where the model's silhouettes overlap the foreground better by
    #: ``wingbeat_gain`` (IoU) and its wing's edges fit no worse than ``wingbeat_ratio``
    #: times the refit's, an edge one of them did not match counting ``wingbeat_miss_px``
    #: (None: not)
    wingbeat_deg: float | None = 20.0
    wingbeat_gain: float = 0.01
    wingbeat_ratio: float = 1.1
    wingbeat_miss_px: float = 15.0


def part_residual_px(model: FlyModel, x: np.ndarray, corr, group: str) -> tuple[float, int]:
    """The mean point-to-ray residual (px) at state x of one part group's own edges
    (register.GROUPS: the body or a wing), and how many edges it has (NaN, 0 without)."""
    sel = corr.group == GROUP_INDEX[group]
    return mean_residual_px(model, x, corr.select(sel)), int(sel.sum())


def turned_about_span(x: np.ndarray, side: str, deg: float) -> np.ndarray:
    """The state with one wing turned by ``deg`` about its own span (the wing frame's y)."""
    out = np.array(x, float)
    sl = WING_SLICES[side]
    out[sl] = turn_about_span(out[sl], deg)
    return out


def span_move_deg(a: np.ndarray, b: np.ndarray, side: str) -> float:
    """The angle (deg) between one wing's span (its wing frame's y axis, in the body
    frame) in two states."""
    sl = WING_SLICES[side]
    ya, yb = wing_spans(np.stack([a[sl], b[sl]]))
    return float(np.rad2deg(np.arccos(np.clip(ya @ yb, -1.0, 1.0))))


def turned_in_plane(x: np.ndarray, side: str, axis: np.ndarray, deg: float) -> np.ndarray:
    """The state with one wing turned by ``deg`` about the world direction ``axis`` (unit,
    through its hinge), the body where it is."""
    from scipy.spatial.transform import Rotation

    out = np.array(x, float)
    sl = WING_SLICES[side]
    body = Rotation.from_quat(out[3:7])
    turn = Rotation.from_rotvec(np.deg2rad(deg) * body.inv().apply(axis))
    out[sl] = (turn * Rotation.from_quat(out[sl])).as_quat()
    return out


def two_view_axis(model: FlyModel, x: np.ndarray, corr, side: str, cameras,
                  cfg: SpanSearchConfig) -> np.ndarray | None:
    """The normal (world, unit) of the plane through the wing's hinge and the two cameras
    that see it, where only two views have ``plane_min_edges`` of its edges and its span
    lies within ``plane_deg`` of that plane; None otherwise."""
    if not cfg.plane_offsets_deg or cfg.plane_deg <= 0 or cameras is None:
        return None
    counts = np.bincount(corr.camera[corr.group == GROUP_INDEX[side]],
                         minlength=len(cameras))
    views = np.flatnonzero(counts >= cfg.plane_min_edges)
    if len(views) != 2:
        return None
    ends = model.transform(x, side, np.array([[0.0, 0.0, 0.0], [0.0, WING_SIDES[side], 0.0]]))
    hinge, span = ends[0], ends[1] - ends[0]
    normal = np.cross(cameras[views[0]].center - hinge, cameras[views[1]].center - hinge)
    length, size = np.linalg.norm(span), np.linalg.norm(normal)
    if not (length > 0 and size > 0):
        return None
    normal = normal / size
    if abs(float(span @ normal)) / length > np.sin(np.deg2rad(cfg.plane_deg)):
        return None
    return normal


def _with_wing(x: np.ndarray, side: str, q: np.ndarray) -> np.ndarray:
    """The state with wing ``side``'s orientation (wing -> body quaternion) set to q."""
    out = np.array(x, float)
    out[WING_SLICES[side]] = q
    return out


def _most_overlap(fits, overlap, floor: float):
    """Of the fits (filter updates, in order), the first whose silhouettes overlap the
    foreground most, where that is over ``floor``, and its overlap; (None, floor) where
    none is."""
    best, best_o = None, floor
    for cand in fits:
        o = overlap(cand.x)
        if o > best_o:
            best, best_o = cand, o
    return best, best_o


def _mark(changed: list, side: str) -> None:
    """Count a wing among those a frame's search changed, once."""
    if side not in changed:
        changed.append(side)


def search_frame(model: FlyModel, x: np.ndarray, correspond, P: np.ndarray,
                 fcfg: FilterConfig, cfg: SpanSearchConfig, sides,
                 cameras=None, overlap=None, beats=None, cut=None
                 ) -> tuple[np.ndarray, list[str]]:
    """One frame's state with the rotation about the span of each wing of ``sides``
    searched again (see the module), and, with ``cameras`` and ``overlap`` (a state's mean
    silhouette IoU), where two views only see it along their plane
    (:func:`two_view_axis`), its turn in that plane, and with ``beats`` too (wing -> its
    orientations one wingbeat before and after, wingbeat.wingbeat_starts), first its fits
    from those; and the wings whose search changed it. ``cut``: part -> the views in which
    it is not whole at x (quality.views_cut; None: whole in all), for the turns of more
    than 90 deg."""
    fit = replace(fcfg, iterations=cfg.iterations)
    too_little = seen_too_little(cut or {}, cfg.far_max_views_cut)  # not turned so far
    changed = []
    again = None  # the refit from x, while x is the frame's pose
    again_o = None  # its overlap, once measured
    for side in sides:
        if again is None:
            again, again_o = update(model, x, P, correspond, fit), None
        starts = [] if beats is None or overlap is None else beats.get(side, [])
        if starts:
            # where the wingbeats before and after had it: taken where the images agree
            base, n = part_residual_px(model, again.x, again.corr, side)

            def fits_no_worse(cand, base=base, n=n, side=side):
                # the wing's edges, one that either fit did not match counting miss_px (a
                # wing fitted to the wrong edges keeps few, and fits them well)
                r, m = part_residual_px(model, cand.x, cand.corr, side)
                cost = missed_edges_cost([base, r], [n, m], cfg.wingbeat_miss_px)
                return bool(m and cost[1] <= cfg.wingbeat_ratio * cost[0])

            fits = (update(model, x, P, correspond, fit, x_start=_with_wing(x, side, q))
                    for q in starts)
            again_o = overlap(again.x) if again_o is None else again_o
            best, o = _most_overlap((c for c in fits if fits_no_worse(c)), overlap,
                                    again_o + cfg.wingbeat_gain)
            if best is not None:
                x, again, again_o = best.x, best, o
                _mark(changed, side)
        axis = (None if overlap is None else
                two_view_axis(model, again.x, again.corr, side, cameras, cfg))
        if axis is not None:
            # along the plane the wing's edges fit a wrong turn as well as the right one
            # (they lie along the same lines): what tells is how much of the silhouettes
            # the model covers
            fits = (update(model, x, P, correspond, fit,
                           x_start=turned_in_plane(x, side, axis, deg))
                    for deg in cfg.plane_offsets_deg)
            again_o = overlap(again.x) if again_o is None else again_o
            best, o = _most_overlap(fits, overlap, again_o + cfg.plane_gain)
            if best is not None:
                x, again, again_o = best.x, best, o
                _mark(changed, side)
        base, n = part_residual_px(model, again.x, again.corr, side)
        if not n:
            continue
        best, best_r = None, np.inf
        for deg in cfg.offsets_deg:
            far = abs(deg) > FAR_DEG
            if far and side in too_little:
                continue
            cand = update(model, x, P, correspond, fit, x_start=turned_about_span(x, side, deg))
            if (cfg.max_span_move_deg is not None and max(
                    span_move_deg(x, cand.x, s) for s in WING_SIDES) > cfg.max_span_move_deg):
                continue  # the fit settled in another pose (of either wing)
            r, m = part_residual_px(model, cand.x, cand.corr, side)
            if m >= 0.5 * n and r < min(best_r, base * (1.0 - (cfg.far_gain if far else cfg.gain))):
                best, best_r = cand.x, r
        if best is not None:
            x, again = best, None
            _mark(changed, side)
    return x, changed


def search_span_rotations(rec, result, segs, *, filter_cfg: FilterConfig,
                          register_cfg: RegisterConfig, cfg: SpanSearchConfig,
                          read_workers: int = 1, process: bool = True, rules=None,
                          store=None):
    """The finished track (track.TrackResult) with each fitted frame's wings searched again
    about their span (see the module); ``result.span_searched`` lists, per wing, the frames
    it changed. With ``rules`` (quality.QualityConfig), the frames it changed are judged
    again at their new pose (:func:`judged_again`), measured where they were fitted.
    ``store`` (pipeline.TargetStore): the frames' targets as the track's passes had them."""
    from .init import registration_model
    from .pipeline import segmented_frames

    out = {s: [] for s in WING_SIDES}
    if not cfg.enabled or not cfg.offsets_deg or not result.n:
        return replace(result, span_searched=out)
    keys = {int(f) for f in result.keyframes}  # poses a person set are kept as set
    rows = {int(k): i for i, k in enumerate(result.frames)
            if result.status[i] not in ("predicted", "lost") and int(k) not in keys
            and np.all(np.isfinite(result.state[i]))}
    if not rows:
        return replace(result, span_searched=out)
    model = registration_model(result.shape)
    P = process_noise(filter_cfg, 1.0 / result.fps)

    def segmented(which):
        return segmented_frames(rec, sorted(which), copy.deepcopy(segs), register_cfg,
                                read_workers=read_workers, process=process, store=store)

    # each wing's own edges at the track's poses, and how well the track's wings fit
    fits, planar, two = {}, set(), set()
    for k, targets in segmented(rows):
        x = result.state[rows[int(k)]]
        corr = register(model, x, rec.cameras, targets, register_cfg)
        if sum(t is not None for t in targets) <= 2:
            two.add(int(k))  # a frame two views see (or one)
        for side in WING_SIDES:
            r, n = part_residual_px(model, x, corr, side)
            if n:
                fits[(int(k), side)] = r
                if two_view_axis(model, x, corr, side, rec.cameras, cfg) is not None:
                    planar.add((int(k), side))
    if not fits:
        return replace(result, span_searched=out)
    worse = cfg.ratio * float(np.median(list(fits.values())))
    todo = {}
    for (k, side), r in fits.items():
        if r > worse or (k, side) in planar:
            todo.setdefault(k, []).append(side)
    beats = {}  # frame -> wing -> its starts from the wingbeats before and after
    if cfg.wingbeat_deg is not None and np.all(np.diff(result.frames) == 1):
        usable = np.zeros(result.n, bool)
        usable[list(rows.values())] = True
        for (i, side), starts in wingbeat_starts(result.state, usable, result.fps,
                                                 min_deg=cfg.wingbeat_deg).items():
            k = int(result.frames[i])
            if k in two and (k, side) in fits:
                beats.setdefault(k, {})[side] = starts
                if side not in todo.get(k, []):
                    todo.setdefault(k, []).append(side)
        for k in todo:  # in the wings' order, as ever
            todo[k] = [s for s in WING_SIDES if s in todo[k]]
    state = result.state.copy()
    work = (model, rec.cameras, P, filter_cfg, register_cfg, cfg, rules is not None)
    measured = {}  # frame -> its measures at the pose the search left (frame_measures)
    for _ in range(max(1, cfg.rounds)):  # each round the wings the last one changed, again
        jobs = ((k, state[rows[k]], targets, todo[k], beats.get(k))
                for k, targets in segmented(todo))
        again = {}
        for k, x, changed, measures in _searched(work, jobs,
                                                 cfg.workers if len(todo) > 1 else 1):
            state[rows[k]] = x
            if changed:
                again[k] = changed
                measured[k] = measures
            for s in changed:
                out[s].append(k)
        todo, beats = again, {}  # the wingbeats' starts once
        if not todo:
            break
    out = {s: sorted(set(v)) for s, v in out.items()}
    result = replace(result, state=state, span_searched=out)
    return result if rules is None or not measured else judged_again(result, measured, rules)


#: evidence (quality.EVIDENCE) from the motion, which :func:`judged_again` leaves
_MOTION_EVIDENCE = ("body_rate_deg_s", "left_wing_speed_deg_s", "right_wing_speed_deg_s")


def frame_measures(model: FlyModel, x: np.ndarray, cameras, targets,
                   register_cfg: RegisterConfig) -> tuple:
    """What the tracker measures of a fitted frame at state x, but for the motion: its
    evidence from the images (quality.state_evidence, without ``_MOTION_EVIDENCE``), mean
    edge residual (px), per-view overlap and matched edges per camera."""
    from .quality import state_evidence

    ev, corr, masks, rpx = state_evidence(model, x, None, 1.0, cameras, targets, register_cfg)
    ev = {name: v for name, v in ev.items() if name not in _MOTION_EVIDENCE}
    return ev, rpx, silhouette_iou(masks, targets), corr.per_camera(len(cameras))


def judged_again(result, measured: dict, rules):
    """The track with the frames of ``measured`` (frame -> :func:`frame_measures` at the
    track's pose there, each a fitted frame) judged again, as the tracker judges its fits
    (quality.part_statuses, ``rules``): their evidence from the images, residual, overlap
    and matched edges, their parts' statuses and their own. The evidence from the motion
    (how fast the body and the wings turned from the frame before) stays the pass's: a
    frame changed alone turns from its neighbours by what the change moved it, not by how
    the fly moved."""
    from .quality import PART_STATUS_COLUMNS, part_statuses

    rows = {int(k): i for i, k in enumerate(result.frames)}
    evidence = {name: np.array(v, float) for name, v in result.evidence.items()}
    residual = np.array(result.residual_px, float)
    iou = np.array(result.iou, float)
    ncorr = np.array(result.correspondences)
    done = [rows[int(k)] for k in sorted(measured)]
    for i, k in zip(done, sorted(measured), strict=True):
        ev, residual[i], iou[i], ncorr[i] = measured[k]
        for name, v in ev.items():
            evidence.setdefault(name, np.full(result.n, np.nan))[i] = v
    flags = part_statuses({name: v[done] for name, v in evidence.items()}, ["fitted"] * len(done),
                          rules)
    parts = {c: list(result.part_status.get(c, result.status)) for c in PART_STATUS_COLUMNS}
    status = list(result.status)
    for j, i in enumerate(done):
        for c in PART_STATUS_COLUMNS:
            parts[c][i] = flags[c][j]
        status[i] = flags["status"][j]
    return replace(result, evidence=evidence, residual_px=residual, iou=iou,
                   correspondences=ncorr, part_status=parts, status=status)


_WORK = None  # what every frame's search needs, for the processes forked to do it


def _search_job(job):
    """One frame's search (:func:`search_frame`): (frame, state, wings changed, and where
    it changed a wing and the track is to be judged again, the frame's measures at the new
    state (:func:`frame_measures`), else None)."""
    model, cameras, P, filter_cfg, register_cfg, cfg, judge = _WORK
    k, x, targets, sides, beats = job

    def correspond(z):
        return register(model, z, cameras, targets, register_cfg)

    def overlap(z):
        return mean_iou(silhouette_iou(part_masks(model, z, cameras, targets), targets))

    far = cfg.far_max_views_cut is not None and any(abs(d) > FAR_DEG for d in cfg.offsets_deg)
    cut = views_cut(model, x, cameras, register_cfg.border_px) if far else None
    x, changed = search_frame(model, x, correspond, P, filter_cfg, cfg, sides, cameras,
                              overlap, beats, cut)
    measures = (frame_measures(model, x, cameras, targets, register_cfg)
                if changed and judge else None)
    return k, x, changed, measures


def _can_fork() -> bool:
    """Whether worker processes can be forked from here: on Linux, from the main thread
    (a fork from another thread can copy a lock it holds into the child) and not from a
    daemonic process (a batch worker), which cannot have children."""
    return (sys.platform.startswith("linux")
            and threading.current_thread() is threading.main_thread()
            and not multiprocessing.current_process().daemon)


def _searched(work, jobs, workers: int):
    """The results of :func:`_search_job` for ``jobs``, in order, from ``workers`` forked
    processes where possible (the frames are segmented here, in order, as ever)."""
    global _WORK
    _WORK = work
    try:
        if workers <= 1 or not _can_fork():
            yield from map(_search_job, jobs)
            return
        with multiprocessing.get_context("fork").Pool(workers) as pool:
            yield from pool.imap(_search_job, jobs)
    finally:
        _WORK = None
