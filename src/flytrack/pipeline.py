"""Frames read and segmented ahead of the tracker, in parallel with it.

Segmentation keeps a history per camera, so it runs in frame order, in one place. Where
the operating system can fork (Linux) and the frames' sources survive a fork (image
files, memory maps; not a video decoder, whose threads do not), that place is a child
process: decoding and segmenting then share nothing with the tracker, not even Python's
interpreter lock, and only each frame's small target masks come back. Otherwise (and
inside a daemonic worker, which cannot start one) it is one thread beside the reader
threads. Either way the targets, their order and the segmenters' history are those of segmenting
every frame in turn; only the speed differs.

A track passes over frames more than once (backward, the repair, the wings' search about
the span). A :class:`TargetStore`, where the track asks for one (``targets_memory_mb``),
keeps each frame's compact targets as the first pass over it in each direction segmented
them, and the later passes take them from there: each frame
is segmented once each way, instead of again for every pass with another history (the
frames of a search only, say), and the passes after the first fit the masks it fitted.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import sys
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor

from .errors import RecordingError
from .io import Recording, iter_frames
from .register import RegisterConfig, finish_targets, raw_targets

__all__ = ["TargetStore", "segmented_frames"]

_AHEAD = 4
_NICE = 10
_PATIENCE_S = 300.0  # a frame that takes longer than this to read: the reader is stuck


def _segment(segs, imgs, rc: RegisterConfig):
    """One frame's compact targets (:func:`raw_targets`) and the seconds it took."""
    t = time.perf_counter()
    sg = [s(img) for s, img in zip(segs, imgs, strict=True)]
    raws = raw_targets(sg, search_px=rc.search_px, search_fraction=rc.search_fraction)
    return raws, time.perf_counter() - t


def _worker(rec, frames, segs, rc, read_workers, out) -> None:
    """The child process: every frame's targets (compact, finished by the tracker), in
    order, then the end (or the error)."""
    try:
        # behind the tracker for the processor: it has time to spare, the tracker has not
        os.nice(_NICE)
    except OSError:
        pass
    try:
        for k, imgs in iter_frames(rec, frames, workers=read_workers):
            out.put(("frame", k, *_segment(segs, imgs, rc)))
        out.put(("end",))
    except RecordingError as exc:
        out.put(("error", str(exc)))
    except Exception as exc:  # noqa: BLE001 (reported to the tracker, which stops there)
        out.put(("error", f"{type(exc).__name__}: {exc}"))


def _in_process(rec, frames, segs, rc, read_workers, timing):
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue(maxsize=2 * _AHEAD)
    proc = ctx.Process(target=_worker, args=(rec, list(frames), segs, rc, read_workers, out),
                       daemon=True)
    proc.start()
    try:
        waited = 0.0
        while True:
            try:
                msg = out.get(timeout=1.0)
            except queue.Empty:
                waited += 1.0
                if not proc.is_alive() or waited > _PATIENCE_S:
                    raise RecordingError(f"{rec.path}: the frame reader stopped (exit code "
                                         f"{proc.exitcode}, {waited:.0f} s without a frame)"
                                         ) from None
                continue
            waited = 0.0
            if msg[0] == "end":
                return
            if msg[0] == "error":
                raise RecordingError(msg[1])
            _, k, raws, seconds = msg
            timing["segment"] += seconds
            yield k, raws
    finally:
        proc.kill()
        proc.join()
        out.close()


def _in_threads(rec, frames, segs, rc, read_workers, timing):
    def segment(imgs):
        raws, seconds = _segment(segs, imgs, rc)
        timing["segment"] += seconds
        return raws

    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = deque()
        failure = None
        try:
            for k, imgs in iter_frames(rec, frames, workers=read_workers):
                pending.append((k, pool.submit(segment, imgs)))
                if len(pending) > _AHEAD:
                    k0, fut = pending.popleft()
                    yield k0, fut.result()
        except RecordingError as exc:  # a frame that cannot be read: the ones before it first
            failure = exc
        while pending:
            k0, fut = pending.popleft()
            yield k0, fut.result()
        if failure is not None:
            raise failure


def _can_fork(rec: Recording) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    if not all(getattr(src, "fork_safe", False) for src in rec.frames):
        return False
    # a fork from a worker thread (a re-track started by the review page's server) can copy
    # a lock another thread holds into the child, which then waits on it for ever
    if threading.current_thread() is not threading.main_thread():
        return False
    return not multiprocessing.current_process().daemon


class TargetStore:
    """Frames' compact targets (register.raw_targets, one list per frame) as the first pass
    over them in each direction segmented them, up to ``max_bytes`` of masks in all.

    The segmentation's histogram carries over from frame to frame (segment.Segmenter), so
    a frame's masks depend on the direction it was reached in: a pass backwards takes the
    targets a pass backwards made, any other pass those of a pass forwards (served the
    forward pass's masks, the backward pass made exp102's stroke and angle of attack worse
    on three of its four runs of seeds 1-2). A frame offered again keeps the targets it
    has."""

    def __init__(self, max_bytes: float = 512 * 2**20):
        self.max_bytes = float(max_bytes)
        self.nbytes = 0
        self._raws = {True: {}, False: {}}  # forward? -> frame -> raws

    def __len__(self) -> int:
        return sum(len(d) for d in self._raws.values())

    def holds(self, k, forward: bool = True) -> bool:
        return int(k) in self._raws[bool(forward)]

    def get(self, k, forward: bool = True):
        return self._raws[bool(forward)][int(k)]

    def put(self, k, raws, forward: bool = True) -> None:
        k, kept = int(k), self._raws[bool(forward)]
        n = sum(r.fg_bits.nbytes + r.body_bits.nbytes for r in raws if r is not None)
        if k not in kept and self.nbytes + n <= self.max_bytes:
            kept[k] = raws
            self.nbytes += n


def segmented_frames(rec: Recording, frames, segs, rc: RegisterConfig, *, read_workers: int,
                     process: bool = True, timing: dict | None = None,
                     store: TargetStore | None = None):
    """``(k, targets)`` of each frame of ``frames``, segmented by ``segs`` in order.

    ``read_workers`` threads decode frames; 0 does everything in the caller's thread, in
    turn. ``process``: segment in a child process where possible (see the module).
    ``timing["segment"]`` adds up the time spent segmenting. ``store``: the frames it holds
    (for this direction: ``frames`` descending is backwards) are taken from it, the others
    segmented (in order, by ``segs``) and offered to it.
    """
    timing = timing if timing is not None else {"segment": 0.0}
    timing.setdefault("segment", 0.0)
    frames = list(frames)
    forward = len(frames) < 2 or frames[1] > frames[0]
    held = set() if store is None else {int(k) for k in frames if store.holds(k, forward)}
    missing = [k for k in frames if int(k) not in held]
    fresh = (_segmented_raw(rec, missing, segs, rc, read_workers, process, timing)
             if missing else iter(()))
    try:
        for k in frames:
            if int(k) in held:
                raws = store.get(k, forward)
            else:
                got = next(fresh, None)  # the missing frames, in the same order
                if got is None:
                    return
                k, raws = got
                if store is not None:
                    store.put(k, raws, forward)
            yield k, finish_targets(raws)
    finally:
        if missing:
            fresh.close()


def _segmented_raw(rec, frames, segs, rc, read_workers, process, timing):
    """``(k, raws)`` of each frame of ``frames``: :func:`segmented_frames`' segmentation."""
    if read_workers <= 0:
        for k, imgs in iter_frames(rec, frames, workers=0):
            raws, seconds = _segment(segs, imgs, rc)
            timing["segment"] += seconds
            yield k, raws
        return
    if process and _can_fork(rec):
        yield from _in_process(rec, frames, segs, rc, read_workers, timing)
    else:
        yield from _in_threads(rec, frames, segs, rc, read_workers, timing)
