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
the worse half) is fitted three times: from where it is, and turned about its span by each
of ``offsets_deg``, the rest of the pose held to the track's by the process noise of one
frame. A turned fit replaces the track's pose where its wing's edges fit ``gain`` (a
fraction) better than the refit's, with at least half as many of them (a wing that hides
its edges behind the body fits the few it keeps well). The wings so changed are searched
again from their new pose, up to ``rounds`` searches in all: a wing further off than one
offset gets there in two.

Done once the track is whole (after the two passes' choice, before the turn-over about the
span is resolved, which is blind to this: a turn of 180 deg leaves the silhouette), a
frame's change does not feed the next frame's prediction, and the track's statuses and
fit measures (residual, overlap, covariance) stand as the passes left them. The frames'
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

from .filter import FilterConfig, mean_residual_px, process_noise, update
from .model import WING_SIDES, WING_SLICES, FlyModel
from .register import GROUP_INDEX, RegisterConfig, register
from .wingflip import turn_about_span

__all__ = ["SpanSearchConfig", "part_residual_px", "search_frame", "search_span_rotations",
           "turned_about_span"]


@dataclass(frozen=True)
class SpanSearchConfig:
    """Options of :func:`search_span_rotations`."""

    enabled: bool = True
    offsets_deg: tuple[float, ...] = (-60.0, 60.0)
    ratio: float = 1.0
    gain: float = 0.1
    iterations: int = 5
    #: processes fitting the frames (each frame's search is independent of the others';
    #: 0 or 1: in the caller's; the results are the same either way)
    workers: int = 2
    #: searches in all: the wings a search changed are searched again from where it put
    #: them (a wing further off than one offset needs two), until none changes
    rounds: int = 3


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


def search_frame(model: FlyModel, x: np.ndarray, correspond, P: np.ndarray,
                 fcfg: FilterConfig, cfg: SpanSearchConfig, sides) -> tuple[np.ndarray, list[str]]:
    """One frame's state with the rotation about the span of each wing of ``sides``
    searched again (see the module), and the wings whose search changed it."""
    fit = replace(fcfg, iterations=cfg.iterations)
    changed = []
    again = None  # the refit from x, while x is the frame's pose
    for side in sides:
        if again is None:
            again = update(model, x, P, correspond, fit)
        base, n = part_residual_px(model, again.x, again.corr, side)
        if not n:
            continue
        best, best_r = None, base * (1.0 - cfg.gain)
        for deg in cfg.offsets_deg:
            cand = update(model, x, P, correspond, fit, x_start=turned_about_span(x, side, deg))
            r, m = part_residual_px(model, cand.x, cand.corr, side)
            if m >= 0.5 * n and r < best_r:
                best, best_r = cand.x, r
        if best is not None:
            x, again = best, None
            changed.append(side)
    return x, changed


def search_span_rotations(rec, result, segs, *, filter_cfg: FilterConfig,
                          register_cfg: RegisterConfig, cfg: SpanSearchConfig,
                          read_workers: int = 1, process: bool = True):
    """The finished track (track.TrackResult) with each fitted frame's wings searched again
    about their span (see the module); ``result.span_searched`` lists, per wing, the frames
    it changed."""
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
                                read_workers=read_workers, process=process)

    # each wing's own edges at the track's poses, and how well the track's wings fit
    fits = {}
    for k, targets in segmented(rows):
        x = result.state[rows[int(k)]]
        corr = register(model, x, rec.cameras, targets, register_cfg)
        for side in WING_SIDES:
            r, n = part_residual_px(model, x, corr, side)
            if n:
                fits[(int(k), side)] = r
    if not fits:
        return replace(result, span_searched=out)
    worse = cfg.ratio * float(np.median(list(fits.values())))
    todo = {}
    for (k, side), r in fits.items():
        if r > worse:
            todo.setdefault(k, []).append(side)
    state = result.state.copy()
    work = (model, rec.cameras, P, filter_cfg, register_cfg, cfg)
    jobs = ((int(k), state[rows[int(k)]], targets,
             [s for s in WING_SIDES if s in todo[int(k)]]) for k, targets in segmented(todo))
    for done in range(max(1, cfg.rounds)):
        if done:  # again, the wings the last round changed, from where it put them
            jobs = ((k, state[rows[k]], targets, todo[k]) for k, targets in segmented(todo))
        again = {}
        for k, x, changed in _searched(work, jobs, cfg.workers if len(todo) > 1 else 1):
            state[rows[k]] = x
            if changed:
                again[k] = changed
            for s in changed:
                out[s].append(k)
        todo = again
        if not todo:
            break
    out = {s: sorted(set(v)) for s, v in out.items()}
    return replace(result, state=state, span_searched=out)


_WORK = None  # what every frame's search needs, for the processes forked to do it


def _search_job(job):
    """One frame's search (:func:`search_frame`): (frame, state, wings changed)."""
    model, cameras, P, filter_cfg, register_cfg, cfg = _WORK
    k, x, targets, sides = job

    def correspond(z):
        return register(model, z, cameras, targets, register_cfg)

    x, changed = search_frame(model, x, correspond, P, filter_cfg, cfg, sides)
    return k, x, changed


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
