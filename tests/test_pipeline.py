"""Frames segmented ahead and kept: pipeline.segmented_frames with a TargetStore."""

import copy
from dataclasses import replace

import numpy as np
import pytest

from flytrack import pipeline
from flytrack.io import load_recording
from flytrack.pipeline import TargetStore, segmented_frames
from flytrack.register import RegisterConfig
from flytrack.segment import make_segmenters


def _boxes(targets):
    return [None if t is None else t.box for t in targets]


def _counting(monkeypatch):
    """The frames pipeline._segment is asked to segment, in order."""
    seen, real = [], pipeline._segment

    def counted(segs, imgs, rc):
        seen.append(len(seen))
        return real(segs, imgs, rc)

    monkeypatch.setattr(pipeline, "_segment", counted)
    return seen


def test_frames_in_the_store_are_taken_from_it_and_the_others_segmented_in_order(
        small_recording, monkeypatch):
    rec = load_recording(small_recording)
    segs = make_segmenters(rec)
    rc = RegisterConfig()
    plain = dict((int(k), t) for k, t in segmented_frames(rec, range(8), copy.deepcopy(segs), rc,
                                                          read_workers=0))
    store = TargetStore()
    first = list(segmented_frames(rec, range(8), copy.deepcopy(segs), rc, read_workers=0,
                                  store=store))
    assert len(store) == 8 and store.nbytes > 0
    for k, t in first:  # the same targets as without a store
        assert _boxes(t) == _boxes(plain[int(k)])
        np.testing.assert_array_equal(t[0].fg, plain[int(k)][0].fg)
    # a frame's targets, changed in the store: the store's are what comes back
    raws = store.get(3)
    store._raws[True][3] = [replace(r, box=(0, 0, r.box[2], r.box[3])) if r else r
                      for r in raws]
    seen = _counting(monkeypatch)
    again = list(segmented_frames(rec, [1, 3, 9, 10], copy.deepcopy(segs), rc, read_workers=0,
                                  store=store))
    assert [int(k) for k, _ in again] == [1, 3, 9, 10]
    assert len(seen) == 2  # frames 9 and 10 only
    assert _boxes(again[1][1])[0][:2] == (0, 0)
    assert store.holds(9) and store.holds(10)
    # a pass backwards is not served a forward pass's targets, but its own direction's
    seen.clear()
    back = list(segmented_frames(rec, [3, 2, 1], copy.deepcopy(segs), rc, read_workers=0,
                                 store=store))
    assert [int(k) for k, _ in back] == [3, 2, 1] and len(seen) == 3
    assert _boxes(back[0][1])[0][:2] != (0, 0)
    assert store.holds(2, forward=False) and store.holds(2)
    list(segmented_frames(rec, [2, 1], copy.deepcopy(segs), rc, read_workers=0, store=store))
    assert len(seen) == 3


def test_a_full_store_keeps_no_more(small_recording):
    rec = load_recording(small_recording)
    store = TargetStore(max_bytes=1)
    out = list(segmented_frames(rec, range(3), make_segmenters(rec), RegisterConfig(),
                                read_workers=0, store=store))
    assert len(out) == 3 and len(store) == 0 and store.nbytes == 0


@pytest.mark.parametrize("process", [True, False])
def test_frames_taken_from_the_store_end_where_a_frame_cannot_be_read(small_recording,
                                                                      process):
    from flytrack.errors import RecordingError

    rec = load_recording(small_recording)
    segs = make_segmenters(rec)
    store = TargetStore()
    list(segmented_frames(rec, range(4), copy.deepcopy(segs), RegisterConfig(),
                          read_workers=0, store=store))
    (small_recording / "cam2" / "000005.png").write_bytes(b"broken")
    rec = load_recording(small_recording)
    got = []
    with pytest.raises(RecordingError, match="000005.png"):
        for k, _ in segmented_frames(rec, range(8), copy.deepcopy(segs), RegisterConfig(),
                                     read_workers=1, process=process, store=store):
            got.append(int(k))
    assert got == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("mb", [512.0, 0.0])
def test_a_track_segments_each_frame_once_each_way_with_a_store(small_recording, monkeypatch, mb):
    """Forward, backward, the wings both ways and the search about the span: with a
    store each frame is segmented once each way (the backward pass's own masks); without
    it (the default), again for each pass."""
    from flytrack.track import TrackConfig, track_recording

    rec = load_recording(small_recording)
    seen = _counting(monkeypatch)
    res = track_recording(rec, frames=range(12),
                          config=TrackConfig(read_workers=0, targets_memory_mb=mb))
    assert res.n == 12
    if mb:
        assert len(seen) == 2 * 12
    else:
        assert len(seen) > 3 * 12
