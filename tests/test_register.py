"""The batched pieces of registration and of the roll constraint against direct references."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from flytrack.camera import Camera, mm_per_px_at
from flytrack.constraints import _roll_step, project, roll_symmetry
from flytrack.kernels import (
    fill_slabs,
    gate,
    occluding_points,
    pluecker_rays,
    search_edges,
    slab_hulls,
)
from flytrack.model import FlyModel, normalize_state
from flytrack.register import FrameTargets, _atlas, _Target
from flytrack.render import bounding_box, fill_parts, fill_projected
from flytrack.synth import make_rig


def _mask(rng, h, w):
    """A blurred blob mask (float32 0..1) of size h x w touching the box's border."""
    m = np.zeros((h, w), np.float32)
    cv2.ellipse(m, (int(rng.integers(0, w)), int(rng.integers(0, h))),
                (int(rng.integers(4, w)), int(rng.integers(3, h))), float(rng.uniform(0, 180)),
                0, 360, 1.0, -1)
    return cv2.GaussianBlur(m, (0, 0), 0.8)


def _reference_search(mask, start, normal, search, step):
    """Edge search in one camera's own mask, exact bilinear, zero outside (the definition)."""
    s = np.arange(-search, search + step / 2, step)
    pos = start[:, None, :] + s[None, :, None] * normal[:, None, :]
    prof = map_coordinates(mask.astype(float), [pos[..., 1], pos[..., 0]], order=1,
                           mode="grid-constant", cval=0.0)
    a, b = prof[:, :-1], prof[:, 1:]
    cross = (a >= 0.5) & (b < 0.5)
    frac = np.where(cross, (a - 0.5) / np.maximum(a - b, 1e-6), 0.0)
    where = s[:-1][None, :] + frac * step
    dist = np.where(cross, np.abs(where), np.inf)
    j = np.argmin(dist, axis=1)
    out = where[np.arange(len(start)), j]
    out[~np.isfinite(dist[np.arange(len(start)), j])] = np.nan
    return out


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_the_atlas_search_is_each_cameras_own_search(seed):
    """Tiling the cameras' masks side by side changes no edge: a search that runs off its
    own tile reads zeros, as off its own mask, never the neighbouring camera's pixels."""
    rng = np.random.default_rng(seed)
    targets = FrameTargets()
    for _ in range(3):
        h, w = int(rng.integers(20, 60)), int(rng.integers(20, 60))
        body, fg = _mask(rng, h, w), _mask(rng, h, w)
        x0, y0 = int(rng.integers(0, 300)), int(rng.integers(0, 300))
        targets.append(_Target(body, fg, body > 0.5, (x0, y0, x0 + w, y0 + h)))
    atlas = _atlas(targets)
    assert _atlas(targets) is atlas  # made once per frame
    n = 200
    cam = rng.integers(0, 3, n)
    channel = rng.integers(0, 2, n)
    box0 = np.array([t.box[:2] for t in targets], float)[cam]
    size = np.array([t.fg.shape[::-1] for t in targets], float)[cam]
    start = box0 + rng.uniform(-0.3, 1.3, (n, 2)) * size  # in, near and off its tile
    ang = rng.uniform(0, 2 * np.pi, n)
    normal = np.column_stack([np.cos(ang), np.sin(ang)])
    got = search_edges(atlas.image, atlas.origin[cam], atlas.size[cam], start - atlas.box[cam],
                       normal, channel.astype(np.int64), np.full(n, 12.0), 1.0)
    for c in range(3):
        for ch in range(2):
            sel = (cam == c) & (channel == ch)
            mask = (targets[c].body, targets[c].fg)[ch]
            want = _reference_search(mask, start[sel] - targets[c].box[:2], normal[sel], 12.0,
                                     1.0)
            np.testing.assert_array_equal(np.isnan(got[sel]), np.isnan(want))
            ok = ~np.isnan(want)
            np.testing.assert_allclose(got[sel][ok], want[ok], atol=1e-5)


@given(st.lists(st.tuples(st.integers(0, 6), st.floats(-50, 50), st.booleans()), min_size=1,
                max_size=80), st.floats(0.5, 3.0), st.floats(1.0, 5.0))
def test_the_gate_keeps_what_lies_near_its_own_groups_median(rows, min_gate, k):
    keys = np.array([r[0] for r in rows])
    off = np.array([r[1] for r in rows])
    ok = np.array([r[2] for r in rows])
    got = gate(off, keys, ok, 7, min_gate, k)
    want = np.zeros(len(rows), bool)
    for g in range(7):
        sel = ok & (keys == g)
        if sel.any():
            med = np.median(off[sel])
            lim = max(min_gate, k * 1.4826 * np.median(np.abs(off[sel] - med)))
            want[sel] = np.abs(off[sel] - med) <= lim
    np.testing.assert_array_equal(got, want)


def test_the_gate_is_per_camera_and_part():
    """An offset that is normal in its own group is kept even if far from the others'."""
    off = np.r_[np.zeros(20) + 0.1, 10.0, np.full(20, 8.0), 8.2]
    keys = np.r_[np.zeros(21, int), np.ones(21, int)]
    keep = gate(off, keys, np.ones(len(off), bool), 2, 2.0, 3.0)
    assert not keep[20]  # 10 px among offsets of 0.1: another object's edge
    assert keep[21:].all()  # 8 px in a group whose median is 8


def test_batched_rays_are_each_cameras_rays():
    cams = make_rig(np.random.default_rng(3), 3, 512)
    rng = np.random.default_rng(4)
    px = rng.uniform(0, 512, (50, 2))
    cam = rng.integers(0, 3, 50)
    n, m = pluecker_rays(px, cam, np.array([c.back_projection for c in cams]),
                         np.array([c.center for c in cams]))
    for c in range(3):
        n0, m0 = cams[c].rays(px[cam == c])
        np.testing.assert_allclose(n[cam == c], n0, atol=1e-12)
        np.testing.assert_allclose(m[cam == c], m0, atol=1e-12)


def _kabsch(src, dst):
    H = np.swapaxes(src, 1, 2) @ dst
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, 1, 2), np.swapaxes(U, 1, 2)
    V[:, :, 2] *= np.sign(np.linalg.det(V @ Ut))[:, None]
    return V @ Ut


def _reference_roll_step(P, model, min_projection, max_roll):
    """Eqs. A1-A6 as written: roll the body matrix, re-solve each wing on its points
    (Kabsch by SVD), with scipy's rotations."""
    out = P.copy()
    R = [Rotation.from_quat(P[:, s]).as_matrix() for s in (slice(3, 7), slice(7, 11),
                                                           slice(11, 15))]
    vL, vR = R[1][:, :, 1], -R[2][:, :, 1]
    aL, aR = np.arctan2(vL[:, 2], vL[:, 1]), np.arctan2(vR[:, 2], vR[:, 1])
    strength = np.minimum(np.hypot(vL[:, 1], vL[:, 2]), np.hypot(vR[:, 1], vR[:, 2]))
    d = (aL + aR - np.pi) / 2
    rho = np.where(strength >= min_projection, (d + np.pi / 2) % np.pi - np.pi / 2, 0.0)
    rho = np.clip(rho, -max_roll, max_roll)
    Rb_new = R[0] @ Rotation.from_rotvec(np.outer(rho, [1.0, 0, 0])).as_matrix()
    out[:, 3:7] = Rotation.from_matrix(Rb_new).as_quat()
    for i, (side, sl) in enumerate((("left_wing", slice(7, 11)), ("right_wing", slice(11, 15))),
                                   start=1):
        X = model.parts[side].points[::8]
        world = (X @ np.swapaxes(R[i], 1, 2) + model.hinges[side]) @ np.swapaxes(R[0], 1, 2)
        target = world @ Rb_new - model.hinges[side]
        out[:, sl] = Rotation.from_matrix(_kabsch(np.broadcast_to(X, target.shape),
                                                  target)).as_quat()
    for sl in (slice(3, 7), slice(7, 11), slice(11, 15)):
        flip = np.sum(out[:, sl] * P[:, sl], axis=1) < 0
        out[flip, sl] *= -1
    return out


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([0.03, 3.0]))
def test_the_compiled_roll_step_is_the_appendix_as_written(seed, max_roll):
    """Horn's quaternion from the points' moments (compiled) against the points' Kabsch
    solution by SVD, for any state, bounded roll or not."""
    model = FlyModel()
    rng = np.random.default_rng(seed)
    P = np.zeros((20, 15))
    P[:, :3] = rng.normal(size=(20, 3))
    P[:, 3:] = Rotation.random(60, random_state=seed).as_quat().reshape(20, 12)
    P = normalize_state(P)
    got = _roll_step(P, model, 0.2, max_roll)
    want = _reference_roll_step(P, model, 0.2, max_roll)
    np.testing.assert_allclose(got, want, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 3), st.sampled_from([None, 0.03]),
       st.sampled_from([0.05, 1.0]))
def test_the_projection_in_one_call_is_its_steps_one_after_the_other(seed, passes, max_roll,
                                                                      spread):
    """w1, then w2 (w1 again and each pass in turn), of states whose quaternions are not
    unit: the compiled call that does them all gives the same bits as the steps."""
    model = FlyModel()
    rng = np.random.default_rng(seed)
    P = spread * rng.normal(size=(int(rng.integers(1, 31)), 15))
    P[:, 3:] += np.tile([0.0, 0.0, 0.0, 1.0], 3)
    steps = normalize_state(normalize_state(P))
    for _ in range(passes):
        steps = _roll_step(steps, model, 0.2, max_roll)
    got = project(P, model, passes=passes, max_roll=max_roll)
    assert np.array_equal(got, steps)
    assert np.array_equal(project(P[0], model, passes=passes, max_roll=max_roll), steps[0])
    assert np.array_equal(roll_symmetry(normalize_state(P), model, passes=passes,
                                        max_roll=max_roll), steps)

def _ellipse_points(cx, cy, a, b, n):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([cx + a * np.cos(t), cy + b * np.sin(t)])


@settings(max_examples=25, deadline=None)
@given(st.floats(8, 30), st.floats(5, 20), st.floats(-0.4, 0.4))
def test_occluding_points_are_the_outline_with_outward_normals(a, b, off):
    """A filled ellipse with model points on its rim and inside: the rim's points are
    kept, the inner ones not, one per contour pixel, each normal pointing outwards."""
    w = h = 80
    cx, cy = 40.0 + off, 40.0 - off
    rim = _ellipse_points(cx, cy, a, b, 400)
    inner = _ellipse_points(cx, cy, 0.6 * a, 0.6 * b, 100)
    sil = np.zeros((h, w), np.uint8)
    cv2.fillPoly(sil, [np.round(rim * 16).astype(np.int32)], 255, cv2.LINE_8, 4)
    contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = contours[0][:, 0, :]
    sign = 1.0 if cv2.contourArea(c, oriented=True) > 0 else -1.0
    pts = np.vstack([rim, inner])
    idx, nrm = occluding_points(c.astype(np.int64), np.array([0, len(c)], np.int64),
                                np.array([sign]), pts, w, h, 3, 0.9)
    assert len(idx) >= 0.8 * len(c) and np.all(idx < len(rim))  # rim points only
    assert len(np.unique(idx)) == len(idx)
    true = (pts[idx] - [cx, cy]) / [a * a, b * b]  # the ellipse's outward normal
    true /= np.linalg.norm(true, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", true, nrm) > 0.7)
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_compiled_residuals_are_the_kinematic_chain_and_eq14(seed):
    """The filter's residuals for many poses at once equal Eq. 14 on the world points of
    Eqs. 5-6 (numpy), for body and wing points alike."""
    from flytrack.camera import point_ray_residual
    from flytrack.register import Correspondences, residuals, world_points

    rng = np.random.default_rng(seed)
    model = FlyModel()
    M = 60
    group = rng.integers(0, 3, M)
    local = rng.normal(size=(M, 3))
    n = rng.normal(size=(M, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    m = np.cross(rng.normal(size=(M, 3)), n)
    z = np.zeros(M)
    corr = Correspondences(group, local, n, m, np.zeros(M, int), z, z, np.zeros((M, 2)),
                           np.zeros((M, 2)), np.zeros((M, 2)))
    poses = np.zeros((7, 15))
    poses[:, :3] = rng.normal(size=(7, 3))
    poses[:, 3:] = Rotation.random(21, random_state=seed).as_quat().reshape(7, 12)
    want = point_ray_residual(world_points(model, poses, group, local), n[None], m[None])
    np.testing.assert_allclose(residuals(model, poses, corr), want, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_a_groups_parts_drawn_in_one_call_are_each_part_drawn_alone(seed):
    """fill_parts (registration's one call per part group) draws exactly what drawing each
    part's projected rings with fill_projected does, the box's origin anywhere."""
    rng = np.random.default_rng(seed)
    origin = rng.integers(-50, 300, 2)
    layout = [((int(rng.integers(2, 8)), int(rng.integers(3, 10))), False),
              ((1, int(rng.integers(3, 20))), True), ((int(rng.integers(2, 5)), 6), False)]
    parts = [origin + rng.uniform(-5, 60, shape + (2,)) for shape, _ in layout]
    one = np.zeros((70, 80), np.uint8)
    fill_parts(np.concatenate([p.reshape(-1, 2) for p in parts]), one, origin, layout)
    each = np.zeros_like(one)
    box = (int(origin[0]), int(origin[1]), int(origin[0]) + 80, int(origin[1]) + 70)
    for p, (_, closed) in zip(parts, layout, strict=True):
        fill_projected(p, each, box, closed_outline=closed)
    assert one.any()
    assert np.array_equal(one, each)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([0.3, 3.0, 40.0]), st.integers(1, 6))
def test_compiled_slab_fill_is_opencvs_fill_of_each_hull(seed, spread, n_u):
    """fill_slabs draws the pixels cv2.fillConvexPoly (LINE_8, sub-pixel) draws of each
    slab's hull, exactly: rings of any size, partly or wholly off the image, degenerate
    (a ring of one point, all points on a line)."""
    rng = np.random.default_rng(seed)
    h, w = (int(v) for v in rng.integers(3, 60, 2))
    n_v = int(rng.integers(1, 12))
    centre = rng.uniform(-20, max(h, w) + 20, 2)
    rings = centre + spread * rng.normal(size=(n_u + 1, n_v, 2))
    if rng.random() < 0.2:  # every point on one line
        rings[..., 1] = centre[1] + 0.37 * (rings[..., 0] - centre[0])
    fixed = np.round(rings * 16).astype(np.int32)
    want = np.zeros((h, w), np.uint8)
    hulls, starts = slab_hulls(fixed)
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        cv2.fillConvexPoly(want, hulls[a:b], 255, cv2.LINE_8, 4)
    got = np.zeros_like(want)
    fill_slabs(got, fixed, 4)
    assert np.array_equal(got, want)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_pixel_sizes_of_several_cameras_at_once_are_each_cameras_own(seed):
    rng = np.random.default_rng(seed)
    cams = make_rig(rng, 3, 512)
    cam = rng.integers(0, 3, 40)
    px = rng.uniform(0, 512, (40, 2))
    depth = rng.uniform(50, 300, 40)
    got = mm_per_px_at(np.array([c.K for c in cams])[cam], px, depth)
    want = np.array([cams[c].mm_per_px_at(px[i], depth[i]) for i, c in enumerate(cam)])
    assert np.array_equal(got, want)


@given(st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)), max_size=8),
       st.lists(st.sampled_from([np.nan, np.inf, -np.inf]), max_size=3),
       st.integers(0, 4))
def test_a_bounding_box_is_that_of_the_finite_pixels_clipped_to_the_image(pts, bad, pad):
    cam = Camera(np.diag([1000.0, 1000.0, 1.0]), np.eye(3), np.array([0.0, 0.0, 100.0]), 640,
                 480)  # (not square: width and height kept apart)
    p = np.array(pts + [(b, 1.0) for b in bad], float).reshape(-1, 2)
    fin = p[np.all(np.isfinite(p), axis=1)]
    got = bounding_box(p, cam, pad=pad)
    if not len(fin):
        assert got == (0, 0, 0, 0)
        return
    want = (np.floor(fin.min(axis=0)) - pad, np.ceil(fin.max(axis=0)) + pad + 1)
    size = np.array([cam.width, cam.height])
    lo, hi = np.clip(want[0], 0, size), np.clip(want[1], 0, size)
    assert got == (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
    assert all(type(v) is int for v in got)
