"""Finding a lost fly again from the masks and tracking from there (repair.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flytrack.io import load_recording
from flytrack.kinematics import wing_angles, wing_quaternion
from flytrack.prior import read_pose_csv
from flytrack.quality import PART_STATUS_COLUMNS
from flytrack.repair import RepairConfig, _search_starts, lost_run_stop, repair_track, search_budget
from flytrack.track import TrackConfig, merge_results, track_recording

from helpers import model_fly_recording


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return model_fly_recording(tmp_path_factory, "repair", frames=30, size=256, fly_px=80.0,
                               seed=32)


def _wing_errors(state, truth):
    """Per frame, the largest stroke or deviation error of either wing (deg)."""
    out = []
    for sl, side in ((slice(7, 11), "left_wing"), (slice(11, 15), "right_wing")):
        d = wing_angles(state[:, sl], side)[:, :2] - wing_angles(truth[:, sl], side)[:, :2]
        out.append(np.rad2deg(np.abs(d)).max(axis=1))
    return np.max(out, axis=0)


@pytest.fixture(scope="module")
def lost_track(flight):
    """A good track of frames 0-19, then lost from frame 8 on: the left wing turned away
    and flagged."""
    rec = load_recording(flight)
    truth = read_pose_csv(flight / "truth.csv")
    off = TrackConfig(repair=RepairConfig(enabled=False))
    good = track_recording(rec, frames=range(0, 20), config=off)
    assert _wing_errors(good.state, truth[good.frames]).max() < 15
    lost = replace(good, state=good.state.copy(), status=list(good.status),
                   part_status={c: list(v) for c, v in good.part_status.items()})
    a = wing_angles(lost.state[8:, 7:11], "left_wing")
    a[:, 0] -= np.sign(a[:, 0]) * np.deg2rad(70.0)  # 70 deg away in stroke
    lost.state[8:, 7:11] = wing_quaternion(a[:, 0], a[:, 1], a[:, 2], "left_wing")
    for i in range(8, lost.n):
        lost.status[i] = "poor_fit"
        lost.part_status["left_wing_status"][i] = "poor_fit"
    assert _wing_errors(lost.state[8:], truth[lost.frames[8:]]).min() > 60
    return lost


def test_a_lost_run_is_found_again_and_tracked_from_both_sides(flight, lost_track):
    rec = load_recording(flight)
    truth = read_pose_csv(flight / "truth.csv")
    lost = lost_track
    fixed, found = repair_track(rec, lost, config=TrackConfig())
    assert found and 8 <= found[0] < 20
    # the repair's time is the track's too: its searches, and its passes' stages added
    assert fixed.timing["repair searches"] > 0
    assert fixed.timing["register+update"] > lost.timing["register+update"]
    err = _wing_errors(fixed.state, truth[fixed.frames])
    assert err[found[0]:].max() < 15, err.round(1)
    assert err[:8].max() < 15  # the frames before the loss are kept
    # a frame from a repair pass is ok by its own evidence, the frame's status by its parts
    for i in range(fixed.n):
        parts = [fixed.part_status[c][i] for c in PART_STATUS_COLUMNS]
        assert (fixed.status[i] == "ok") == all(p == "ok" for p in parts)
    assert sum(s == "ok" for s in fixed.status) > sum(s == "ok" for s in lost.status)


def test_nothing_to_repair_costs_nothing(flight):
    rec = load_recording(flight)
    res = track_recording(rec, frames=range(0, 10))
    assert res.found_again == []
    assert all(s == "ok" for s in res.status)


def test_a_pass_stopped_where_the_fly_was_lost_is_tracked_to_the_end(flight, lost_track):
    # the first pass stops once the fly is lost (stop_after): frames 0-15 only
    rec = load_recording(flight)
    truth = read_pose_csv(flight / "truth.csv")
    short = merge_results(lost_track, {int(f): (lost_track, i)
                                       for i, f in enumerate(lost_track.frames) if f <= 15})
    assert short.frames[-1] == 15
    fixed, found = repair_track(rec, short, config=TrackConfig(), until=19)
    assert list(fixed.frames) == list(range(20))
    assert found and 8 <= found[0] <= 15
    err = _wing_errors(fixed.state, truth[fixed.frames])
    assert err[found[0]:].max() < 15, err.round(1)
    # with no run searched (none as long as min_span), the frames after the pass are still
    # tracked, on from its end, in passes that stop where the fly is lost while searches
    # are left
    for stop_after in (None, 2):
        tracked, _ = repair_track(rec, short, config=TrackConfig(
            repair=RepairConfig(min_span=100, stop_after=stop_after)), until=19)
        assert list(tracked.frames) == list(range(20))
        assert np.all(np.isfinite(tracked.state))


def test_a_run_right_after_a_pose_found_is_searched_as_soon_as_it_may_be():
    # every 12th frame of the run from its first...
    assert list(_search_starts(33, 55, [], 12)) == [33, 45]
    assert list(_search_starts(5, 9, [], 12)) == [5]
    # ...but not within 12 frames after a pose found, and from the first frame after
    # (a run that begins 6 frames after one: searched at 39 and 51, not only at 45)
    assert list(_search_starts(33, 55, [27], 12)) == [39, 51]
    assert list(_search_starts(33, 55, [40], 12)) == [33, 52]
    assert list(_search_starts(33, 55, [10, 60], 12)) == [33, 45]
    # a run that ends within them is searched once, at its first frame (the pass from the
    # pose found was flagged there)
    assert list(_search_starts(33, 40, [27, 30], 12)) == [33]
    assert list(_search_starts(42, 48, [41], 12)) == [42]


def test_the_search_budget_is_per_frame_at_6000_and_per_second_below():
    cfg = RepairConfig()
    assert search_budget(600, 6000.0, cfg) == 48  # 8 per 100 frames
    assert search_budget(600, 6000.00006, cfg) == search_budget(600, 5999.9999, cfg) == 48
    assert search_budget(600, 12000.0, cfg) == 48
    assert search_budget(100, 6000.0, cfg) == 12  # at least 12
    # half the frames per second of flight: as many searches as at 6000 frames/s
    assert search_budget(300, 3000.0, cfg) == 48
    assert search_budget(123, 3000.0, cfg) == 20


def test_lost_run_stop_counts_flagged_frames_in_a_row():
    stop = lost_run_stop(3)
    seq = ["ok", "poor_fit", "poor_fit", "ok", "poor_fit", "predicted", "poor_fit", "ok"]
    assert [stop(k, None, s) for k, s in enumerate(seq)] == [False] * 6 + [True, False]


def test_the_first_pass_stops_where_the_fly_is_lost(flight, monkeypatch):
    # the tracker's own first pass ends once stop_after frames in a row are flagged, and
    # the repair (given the last frame) tracks the rest
    import flytrack.repair as repair

    seen = {}

    def spy(rec, result, **kw):
        seen["frames"], seen["until"] = list(result.frames), kw.get("until")
        return result, []

    monkeypatch.setattr(repair, "repair_track", spy)
    monkeypatch.setattr(repair, "lost_run_stop", lambda n: (lambda k, x, status: k >= 5))
    import flytrack.track as track

    monkeypatch.setattr(track, "lost_run_stop", repair.lost_run_stop)
    track_recording(load_recording(flight), frames=range(0, 12))
    assert seen == {"frames": list(range(6)), "until": 11}
    off = TrackConfig(repair=RepairConfig(stop_after=None))
    track_recording(load_recording(flight), frames=range(0, 12), config=off)
    assert seen == {"frames": list(range(12)), "until": 11}
