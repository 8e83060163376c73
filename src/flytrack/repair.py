"""Finding a lost fly again, and tracking the frames around it from both sides.

Tracking is offline, so a failure need not be carried to the end of the recording. After
the forward pass, each run of at least ``min_span`` flagged frames (quality.py) is searched
for the fly from its masks alone (the automatic initialization, with the track's own shape)
every ``search_every`` frames, not within that many after a pose found (a run that begins
sooner is searched from the first frame after, and one that ends sooner at its first),
within a budget of searches per frame (per second of flight below ``budget_fps``:
search_budget). One frame's masks do not decide the body: a pose rolled over by 90 deg,
or turned end for end, can explain the silhouettes about as well (a small fly's head and
tail look alike). So the search tries only bodies within reach of the last ``ok`` frame
before the run (the tracker's body-rate bound over the time between, plus
``reach_margin_deg``, at most ``max_reach_deg``), and a pose found is taken only when it
is judged ``ok`` and another search ``pair_gap`` frames later finds a body within
``agree_deg`` of it (or, close to the last ``ok`` frame, where the reach is at most
``alone_reach_deg``, finds none). (A third search where the two disagree was tried: it
took wrong poses more often than it found right ones, README.)

From a pose taken, the fly is tracked forward (until it meets the earlier track again,
agreeing, where that was ``ok``, or is lost again) and backward over the flagged run. Each
pass replaces the frames it covers when it has fewer flagged parts than they have (frame
by frame, the better-looking of two would often be a wrong frame that happens to look
right); the backward one only when it arrives at the body of the last ``ok`` frame before
the run, where there is one.

A lost fly is not tracked on to the end first: the tracker's forward pass stops once
``stop_after`` frames in a row are flagged, and the frames after it are tracked here, from
a pose found or, where none is, on from the pass's last frames (their motion carried on).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace

import numpy as np

from .errors import RecordingError
from .model import body_turn_deg, wing_turn_deg

__all__ = ["RepairConfig", "lost_run_stop", "repair_track", "search_budget"]


@dataclass(frozen=True)
class RepairConfig:
    """Options of the search for a lost fly (see the module)."""

    enabled: bool = True
    min_span: int = 4
    search_every: int = 12
    pair_gap: int = 2
    agree_deg: float = 20.0
    #: a pose found where the second search finds none is taken alone when the body can
    #: have turned at most this far since the last ok frame (the search tried no other)
    alone_reach_deg: float = 45.0
    reach_margin_deg: float = 20.0
    max_reach_deg: float = 90.0
    #: searches per 100 frames tracked (at least 12 in all): each costs about half a second
    searches_per_100: float = 8.0
    #: below this frame rate, as many searches per second of flight as at it (a fly is
    #: lost about as often per wingbeat, whatever the frames per wingbeat)
    budget_fps: float = 6000.0
    #: where the earlier track was ok, the new one ends once it agrees for this many frames
    rejoin_frames: int = 3
    rejoin_deg: float = 10.0
    #: a forward pass from a pose found ends once this many frames in a row are flagged
    lost_again: int = 8
    #: the first forward pass ends once this many frames in a row are flagged, and the
    #: repair searches from there and tracks on (None: a lost fly is tracked to the end
    #: first; the repair's passes replace those frames anyway, at the cost of tracking it)
    stop_after: int | None = 30


def lost_run_stop(n: int):
    """A ``stop`` for track_recording: True once ``n`` frames in a row are not ``ok``."""
    run = [0]

    def stop(k, x, status) -> bool:
        run[0] = run[0] + 1 if status != "ok" else 0
        return run[0] >= n

    return stop


def _lead(result, h: int = 8):
    """The last frames of a result, in a row (at most ``h``), its last covariance and how
    many frames at its end were predicted, not fitted: for a pass that goes on from it."""
    f = np.asarray(result.frames[-h:])
    n = 1
    while n < len(f) and f[-n - 1] == f[-n] - 1:
        n += 1
    unfitted = 0
    while (unfitted < result.n
           and result.status[result.n - 1 - unfitted] in ("predicted", "lost")):
        unfitted += 1
    return result.state[-n:], result.covariance[-1], unfitted


def _flagged_spans(result, min_span: int) -> list[tuple[int, int]]:
    """(first, last) frame of each run of at least ``min_span`` frames not ``ok``."""
    bad = np.array([s != "ok" for s in result.status], bool)
    out, start = [], None
    for i, b in enumerate(np.r_[bad, False]):
        if b and start is None:
            start = i
        elif not b and start is not None:
            if i - start >= min_span:
                out.append((int(result.frames[start]), int(result.frames[i - 1])))
            start = None
    return out


def search_budget(n_frames: int, fps: float, cfg: RepairConfig) -> int:
    """How many searches a repair of ``n_frames`` frames at ``fps`` may make:
    ``searches_per_100`` per 100 frames, at least 12, and below ``budget_fps`` as many per
    second of flight as at that rate."""
    slower = cfg.budget_fps / fps if fps < 0.99 * cfg.budget_fps else 1.0
    return max(12, int(np.ceil(cfg.searches_per_100 * n_frames / 100.0 * slower)))


def _search_starts(first: int, last: int, found_at, every: int):
    """The frames of the flagged run ``first``..``last`` where a search starts: every
    ``every``-th from its first, but not within ``every`` frames after a pose found
    (``found_at``), where the next starts as soon as it may (a run that begins right
    after one is searched there, not only from the next frame of the grid on). A run
    that lies whole within those frames is searched once, at its first: the pass from
    the pose found was flagged there, so a search is what is left to find the fly."""
    a, searched = first, False
    while a <= last:
        recent = [f for f in found_at if 0 <= a - f < every]
        if recent:
            a = max(recent) + every
            continue
        searched = True
        yield a
        a += every
    if not searched:
        yield first


def _search(rec, frames, model, segs, track_cfg, near=None, near_deg=180.0):
    """The fly (of ``model``'s shape) found from the masks at each of ``frames``, segmented
    by ``segs``: frame -> state, or None where none was found or it is not judged ok.
    ``near``, ``near_deg``: the body is sought within that reach of ``near``'s only."""
    from .autoinit import AutoInitConfig, auto_initialize
    from .pipeline import segmented_frames
    from .quality import frame_status, state_evidence, tracking_rules

    # the start's own judgement is left to the quality rules, which know the track's fly
    acfg = AutoInitConfig(fit_shape=False, keep_scale=True, min_iou=0.0, max_residual_px=1e3,
                          max_residual_bl=1.0, min_wing_precision=0.0)
    rc = track_cfg.register
    shape = model.shape
    # fresh segmenters (their mixture and history start anew) with the backgrounds kept:
    # an estimated background is not estimated again for every search
    segs = copy.deepcopy(segs)
    out = {}
    for k, targets in segmented_frames(rec, frames, segs, rc, read_workers=0):
        try:
            found = auto_initialize(rec.cameras, targets, shape, cfg=acfg,
                                    filter_cfg=track_cfg.filter, register_cfg=rc,
                                    near=near, near_deg=near_deg)
        except RecordingError:
            out[k] = None
            continue
        x = found.state
        ev = state_evidence(model, x, None, 1.0 / rec.fps, rec.cameras, targets, rc)[0]
        out[k] = x if frame_status(ev, cfg=tracking_rules(track_cfg.quality)) == "ok" else None
    return out


def repair_track(rec, result, *, prior=None, config=None, progress=None, segmenters=None,
                 until: int | None = None, store=None):
    """The result with its flagged runs searched and tracked again (see the module).

    Returns the repaired result and the frames where the fly was found again.
    ``segmenters``: the recording's unused segmenters (made here when not given).
    ``until``: the last frame to track, when the result's forward pass stopped before it
    (``stop_after``): the frames after are tracked here. ``store``: the frames' targets
    as the track's passes segmented them (pipeline.TargetStore).
    """
    from .init import registration_model
    from .segment import make_segmenters
    from .track import TrackConfig, frame_rank, frame_rows, merge_results, track_recording

    tcfg = config or TrackConfig()
    cfg = tcfg.repair
    if not cfg.enabled or result.n == 0:
        return result, []
    # the passes of the repair do not repair themselves
    inner = tcfg.one_pass()
    last = int(result.frames[-1]) if until is None else max(int(until), int(result.frames[-1]))
    rate = tcfg.max_body_rate_deg_s or 3.0e4  # deg/s: how fast a fly's body can turn
    model = registration_model(result.shape)
    segs = segmenters if segmenters is not None else make_segmenters(rec, tcfg.segment)
    found_at: list[int] = []
    tried: set[int] = set()
    searches = 0
    handled: set[tuple[int, int]] = set()
    # per frame to track, to ``last`` (a first pass stopped where the fly was lost has fewer)
    budget = search_budget(last - int(result.frames[0]) + 1, rec.fps, cfg)
    timing = dict(result.timing)  # the first pass's, and the repair's own added to it
    timing["repair searches"] = 0.0

    def spent(part):
        for k, v in part.timing.items():
            timing[k] = timing.get(k, 0.0) + v
        return part

    while True:
        spans = [s for s in _flagged_spans(result, cfg.min_span) if s not in handled]
        if not spans or searches >= budget:
            # the frames after a pass that stopped where the fly was lost: tracked on from
            # its last frame (until lost again while searches are left, then to the end)
            end = int(result.frames[-1])
            if end >= last:
                break
            stop = (lost_run_stop(cfg.stop_after)
                    if searches < budget and cfg.stop_after else None)
            tail = spent(track_recording(rec, frames=range(end + 1, last + 1), prior=prior,
                                         config=inner, shape=result.shape, lead=_lead(result),
                                         stop=stop, progress=progress, segmenters=segs,
                                         store=store))
            if not tail.n:
                break
            result = merge_results(result, {**frame_rows(result), **frame_rows(tail)},
                                   message=tail.message)
            if tail.message:  # a corrupt frame: what was tracked so far
                break
            continue
        s, e = spans[0]
        handled.add((s, e))
        before = [i for i, f in enumerate(result.frames) if f < s and result.status[i] == "ok"]
        last_ok = (int(result.frames[before[-1]]), result.state[before[-1]]) if before else None
        anchor = None
        for a in _search_starts(s, e, found_at, cfg.search_every):
            b = a + cfg.pair_gap
            if b > last or searches >= budget:
                break
            if a in tried:  # not again where a search was made
                continue
            tried.add(a)
            searches += 2
            reach = 180.0 if last_ok is None else min(
                rate * (a - last_ok[0]) / rec.fps + cfg.reach_margin_deg, cfg.max_reach_deg)
            near = None if last_ok is None else last_ok[1]
            t0 = time.perf_counter()
            got = _search(rec, [a, b], model, segs, inner, near, reach)
            timing["repair searches"] += time.perf_counter() - t0

            xa, xb = got.get(a), got.get(b)
            if xa is None or (xb is not None and body_turn_deg(xa, xb) > cfg.agree_deg):
                continue
            if xb is None and reach > cfg.alone_reach_deg:  # only close to the last ok
                continue
            if last_ok is not None and body_turn_deg(last_ok[1], xa) > reach:
                continue
            anchor = (a, xa)
            break
        if anchor is None:
            continue
        a, xa = anchor
        found_at.append(a)
        rows = frame_rows(result)
        old = {f: i for f, (_, i) in rows.items()}
        runs = {"agree": 0}
        lost = lost_run_stop(cfg.lost_again)

        def rejoined(k, x, status, old=old, runs=runs, before=result, lost=lost):
            if lost(k, x, status):  # lost again: the next search takes it from here
                return True
            i = old.get(int(k))
            if i is None or before.status[i] != "ok":
                runs["agree"] = 0
                return False
            close = max(body_turn_deg(x, before.state[i]),
                        wing_turn_deg(x, before.state[i])) <= cfg.rejoin_deg
            runs["agree"] = runs["agree"] + 1 if close else 0
            return runs["agree"] >= cfg.rejoin_frames

        fwd = spent(track_recording(rec, frames=range(a, last + 1), prior=prior,
                                    config=inner, shape=result.shape, initial=xa,
                                    stop=rejoined, progress=progress, segmenters=segs,
                                    store=store))
        back = spent(track_recording(rec, frames=range(a, s - 1, -1), prior=prior,
                                     config=inner, shape=result.shape, initial=xa,
                                     progress=progress, segmenters=segs, store=store))
        # each pass as a whole, where it has fewer flagged parts than the track it would
        # replace: frame by frame, the best-looking of two would often be a wrong frame
        # that happens to look right
        changed = False
        passes = [fwd]
        if last_ok is None or (back.n and int(back.frames[-1]) == s and body_turn_deg(
                back.state[-1], last_ok[1]) <= cfg.agree_deg + rate * (s - last_ok[0])
                / rec.fps):
            passes.append(back)
        for part in passes:
            new = sum(frame_rank(part, i)[0] for i in range(part.n))
            now = sum(frame_rank(*rows[int(f)])[0] if int(f) in rows else 4
                      for f in part.frames)
            if new < now:
                changed = True
                rows.update(frame_rows(part))
        if changed:
            result = merge_results(result, rows)
        else:
            found_at.pop()
    return replace(result, timing=timing), found_at
