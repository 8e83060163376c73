"""Segmentation: background, noise, the body/appendage mixture, and truth masks."""

from __future__ import annotations

import cv2
import h5py
import numpy as np
import pytest

from flytrack.errors import InputError
from flytrack.io import load_recording
from flytrack.segment import (
    Mixture,
    SegmentConfig,
    Segmenter,
    estimate_background,
    estimate_noise,
    fit_mixture,
    make_segmenters,
    mixture_threshold,
)
from flytrack.synth import LABEL_BITS, SynthConfig, synthesize


@pytest.fixture(scope="module")
def seg_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("seg") / "rec"
    synthesize(out, SynthConfig(frames=30, size=256, fly_px=70.0, seed=77))
    return out


def _iou(a, b):
    return np.count_nonzero(a & b) / max(np.count_nonzero(a | b), 1)


def test_masks_match_the_truth_on_a_short_recording(seg_recording):
    rec = load_recording(seg_recording)
    segs = make_segmenters(rec)
    fg_iou, body_iou, legs_in_body, body_px, pipette_fg = [], [], 0, 0, 0
    with h5py.File(seg_recording / "truth_masks.h5") as f:
        for c, cam in enumerate(rec.cameras):
            pipette = f[f"pipette/{cam.name}"][()] > 0
            for k in range(rec.n_frames):
                s = segs[c](rec.frames[c][k])
                lab = f[cam.name][k]
                t_body = (lab & LABEL_BITS["body"]) > 0
                fg, body = s.full(), s.full("body")
                fg_iou.append(_iou(fg, lab > 0))
                body_iou.append(_iou(body, t_body))
                legs_in_body += np.count_nonzero(body & ((lab & LABEL_BITS["legs"]) > 0)
                                                 & ~t_body)
                body_px += np.count_nonzero(body)
                near = cv2.dilate((lab > 0).view(np.uint8), np.ones((5, 5), np.uint8)) > 0
                pipette_fg += np.count_nonzero(fg & pipette & ~near)
    assert np.median(fg_iou) >= 0.88
    assert np.median(body_iou) >= 0.85
    assert min(min(fg_iou), min(body_iou)) >= 0.6
    assert legs_in_body < 0.04 * body_px
    # pipette pixels more than 2 px from the fly never become foreground
    assert pipette_fg == 0


def test_estimated_background_matches_the_given_one(seg_recording):
    rec = load_recording(seg_recording)
    given = rec.background(0) * 255
    est = estimate_background(rec.frames[0], rec.n_frames, samples=30)
    noise = estimate_noise(rec.frames[0][0], given)
    assert 0.005 < noise < 0.03  # the generator's default is 0.012 of white
    with h5py.File(seg_recording / "truth_masks.h5") as f:
        ever = (f["cam1"][()].max(axis=0) > 0).view(np.uint8)  # this short take-off barely moves
    never_fly = cv2.dilate(ever, np.ones((9, 9), np.uint8)) == 0  # nor its blurred rim
    # within a few noise sigmas wherever the fly never is, pipette included (it cancels)
    rel = np.abs(est - given)[never_fly] / given[never_fly]
    assert np.percentile(rel, 99.9) < 4 * noise


def test_background_of_a_moving_dark_blob():
    rng = np.random.default_rng(0)
    bg = np.full((40, 60), 200.0)
    frames = []
    for k in range(20):
        f = bg + rng.normal(0, 2, bg.shape)
        f[10:20, 3 * k:3 * k + 8] = 30  # the blob covers each pixel in < 20 % of frames
        frames.append(f.astype(np.float32))
    est = estimate_background(frames, 20, samples=20)
    assert np.abs(est - 200).max() < 8


def test_mixture_recovers_two_gaussians_and_their_valley():
    rng = np.random.default_rng(1)
    v = np.concatenate([rng.normal(0.15, 0.03, 3000), rng.normal(0.65, 0.08, 5000)])
    mix = fit_mixture(v, bins=128)
    assert mix.mean[0] == pytest.approx(0.15, abs=0.01)
    assert mix.mean[1] == pytest.approx(0.65, abs=0.01)
    assert mix.std[1] == pytest.approx(0.08, abs=0.01)
    assert mix.weight[0] == pytest.approx(3 / 8, abs=0.02)
    thr = mixture_threshold(mix)
    assert 0.22 < thr < 0.45
    # a warm start from the answer stays there
    again = fit_mixture(v, init=mix)
    assert np.allclose(again.mean, mix.mean, atol=1e-3)


def test_unimodal_values_have_no_threshold():
    rng = np.random.default_rng(2)
    mix = fit_mixture(rng.normal(0.5, 0.1, 4000))
    assert mixture_threshold(mix) is None
    lopsided = Mixture((0.2, 0.6), (0.05, 0.1), (0.01, 0.99))
    assert mixture_threshold(lopsided) is None


def _frame_with_fly(bg, rng, *, wings=True):
    f = bg * (1 + rng.normal(0, 0.01, bg.shape))
    f[40:60, 40:90] *= 0.15  # body
    if wings:
        f[20:40, 50:80] *= 0.65  # wing
    return np.clip(f, 0, 255).astype(np.uint8)


def test_bad_frames_get_a_status_not_an_exception():
    rng = np.random.default_rng(3)
    bg = np.full((100, 120), 210.0, np.float32)
    seg = Segmenter(bg, name="camX")
    good = seg(_frame_with_fly(bg, rng))
    assert good.status == "ok" and good.n_body > 500
    black = seg(np.zeros((100, 120), np.uint8))
    assert black.status == "bad_frame" and "darker than the background" in black.message
    assert black.n_foreground == 0
    white = seg(np.full((100, 120), 255, np.uint8))
    assert white.status == "no_fly" and white.n_foreground == 0
    empty = seg(np.clip(bg * (1 + rng.normal(0, 0.01, bg.shape)), 0, 255).astype(np.uint8))
    assert empty.status == "no_fly"
    with pytest.raises(InputError, match=r"camX: expected a frame of the background's size "
                                         r"120x100, got 60x50"):
        seg(np.zeros((50, 60), np.uint8))


def test_not_bimodal_keeps_the_last_threshold():
    rng = np.random.default_rng(4)
    bg = np.full((100, 120), 210.0, np.float32)
    seg = Segmenter(bg, SegmentConfig(history_frames=0))
    first = seg(_frame_with_fly(bg, rng))
    assert first.status == "ok"
    body_only = seg(_frame_with_fly(bg, rng, wings=False))
    assert body_only.status == "kept_threshold" and body_only.threshold == first.threshold
    assert "not bimodal" in body_only.message
    assert body_only.n_body > 500  # the body is still found with the kept threshold


def test_background_must_be_an_image():
    with pytest.raises(InputError, match="expected a 2-D background"):
        Segmenter(np.ones((3, 4, 5)))
    with pytest.raises(InputError, match="expected a bright background"):
        Segmenter(np.zeros((4, 5)))
