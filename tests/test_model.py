"""The generative fly model and its kinematic chain (Eqs. 5-6)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flytrack.errors import InputError
from flytrack.model import (
    PARTS,
    FlyModel,
    FlyShape,
    align_state,
    identity_state,
    make_state,
    normalize_state,
    split_state,
    wing_spans,
)

from helpers import same_rotation

MODEL = FlyModel()


def test_default_shape_is_a_female_drosophila_centred_on_its_body():
    s = FlyShape()
    assert s.length == pytest.approx(2.5, abs=0.01)
    assert 2.2 < s.wing_length < 2.6
    assert np.allclose(0.5 * (s.head_tip + s.tail), 0.0, atol=1e-9)
    body = MODEL.parts["body"].points
    width = body[:, 1].max() - body[:, 1].min()
    height = body[:, 2].max() - body[:, 2].min()
    assert 0.85 < width < 1.15
    assert width / height == pytest.approx(1.2, rel=0.05)  # elliptical, 20 % wider


def test_scaling_is_uniform():
    s = FlyShape()
    big = s.scaled(1.15)
    assert big.length == pytest.approx(1.15 * s.length)
    assert big.wing_length == pytest.approx(1.15 * s.wing_length)
    m = FlyModel(big)
    for p in PARTS:
        assert np.allclose(m.parts[p].points, 1.15 * MODEL.parts[p].points)
    with pytest.raises(InputError, match="positive scale factor"):
        s.scaled(0.0)


def test_centered_moves_the_origin_to_the_head_tail_midpoint():
    s = FlyShape(centerline=((-1.0, 0.1), (-0.5, 0.0), (0.0, 0.0), (0.4, 0.0), (0.8, 0.0)))
    c = s.centered()
    assert np.allclose(0.5 * (c.head_tip + c.tail), 0.0, atol=1e-12)
    assert c.length == pytest.approx(s.length)


def test_shape_validation_names_the_field():
    with pytest.raises(InputError, match=r"centerline with shape \(5, 2\)"):
        FlyShape(centerline=((0, 0), (1, 0)))
    with pytest.raises(InputError, match="x increasing"):
        FlyShape(centerline=((0, 0), (-1, 0), (1, 0), (2, 0), (3, 0)))
    with pytest.raises(InputError, match="body_radius"):
        FlyShape(body_radius=(0.1, -0.2, 0.3, 0.0))


def test_meshes_are_closed_or_planar_and_index_their_points():
    for p in PARTS:
        g = MODEL.parts[p]
        assert g.triangles.min() >= 0 and g.triangles.max() < len(g.points)
    wing = MODEL.parts["right_wing"].points
    assert np.allclose(wing[:, 2], 0.0)
    assert wing[:, 1].min() >= -1e-9  # right wing spans +y
    assert MODEL.parts["left_wing"].points[:, 1].max() <= 1e-9
    # leading edge towards +x, the wing is wider behind the span axis
    assert wing[:, 0].max() > 0 > wing[:, 0].min()


def test_wing_outline_is_a_closed_b_spline_with_20_control_points():
    s = FlyShape()
    assert np.asarray(s.wing_outline).shape == (20, 2)
    outline = MODEL.parts["right_wing"].rings[0]
    step = np.linalg.norm(np.diff(np.vstack([outline, outline[:1]]), axis=0), axis=1)
    assert step.max() < 3 * np.median(step)  # closed: no gap between last and first point


quats = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2)
vec = st.tuples(*[st.floats(-10, 10)] * 3)


@given(vec, quats, quats, quats)
def test_kinematic_chain_is_eq5(T, qb, ql, qr):
    p = normalize_state(make_state(T, qb, ql, qr))
    Rb = Rotation.from_quat(p[3:7]).as_matrix()
    for side, q in (("left_wing", p[7:11]), ("right_wing", p[11:15])):
        X = MODEL.parts[side].points
        Rw = Rotation.from_quat(q).as_matrix()
        expected = (Rb @ (Rw @ X.T + MODEL.hinges[side][:, None])).T + p[:3]
        assert np.allclose(MODEL.transform(p, side, X), expected)
    body = MODEL.transform(p, "body", MODEL.parts["body"].points)
    assert np.allclose(body, MODEL.parts["body"].points @ Rb.T + p[:3])


def test_world_points_vectorised_over_poses_match_one_by_one():
    rng = np.random.default_rng(3)
    poses = normalize_state(np.column_stack([rng.normal(size=(31, 3)),
                                             rng.normal(size=(31, 12))]))
    many = MODEL.world_points(poses)
    for k in (0, 17, 30):
        one = MODEL.world_points(poses[k])
        for p in PARTS:
            assert many[p].shape[0] == 31
            assert np.allclose(many[p][k], one[p])


def test_landmarks_at_identity():
    lm = MODEL.landmarks(identity_state())
    s = MODEL.shape
    assert np.allclose(lm["head"], s.head_tip) and np.allclose(lm["tail"], s.tail)
    assert np.allclose(lm["right_hinge"], s.hinge)
    assert lm["right_tip"][1] == pytest.approx(s.hinge[1] + s.wing_length)
    assert lm["left_tip"][1] == pytest.approx(-s.hinge[1] - s.wing_length)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([(15,), (2, 15), (31, 15), (3, 4, 15)]))
def test_normalize_and_align_state_are_each_quaternion_on_its_own(seed, shape):
    """The three quaternions of every state, normalised and sign-aligned at once, are each
    one's own normalisation and sign choice, to the bit (NaN where a quaternion is 0)."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=shape) * rng.choice([1e-3, 1.0, 1e3])
    p[..., 7:11] *= rng.random() < 0.2  # a wing quaternion of zeros now and then
    ref = rng.normal(size=shape if rng.random() < 0.5 else (15,))
    want_n, want_a = p.copy(), p.copy()
    for s in (slice(3, 7), slice(7, 11), slice(11, 15)):
        q = p[..., s]
        with np.errstate(invalid="ignore"):
            want_n[..., s] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        dot = np.sum(q * ref[..., s], axis=-1, keepdims=True)
        want_a[..., s] = np.where(dot < 0, -q, q)
    with np.errstate(invalid="ignore"):
        got_n = normalize_state(p)
    assert np.array_equal(got_n, want_n, equal_nan=True)
    assert np.array_equal(align_state(p, ref), want_a)
    assert np.array_equal(p[..., :3], got_n[..., :3])


def test_normalize_state_gives_unit_quaternions_with_the_same_rotation():
    p = make_state([1.0, 2, 3], [0, 0, 0, -2.0], [1.0, 1, 0, 0], [0.1, 0.2, 0.3, 0.4])
    n = normalize_state(p)
    for _, q0, q1 in zip(range(3), split_state(p)[1:], split_state(n)[1:], strict=False):
        assert np.linalg.norm(q1) == pytest.approx(1.0)
        assert same_rotation(q0 / np.linalg.norm(q0), q1)
    with pytest.raises(InputError, match=r"pose with shape \(\.\.\., 15\)"):
        normalize_state(np.zeros(14))


@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1))
def test_a_wings_span_is_its_rotations_y_axis(v):
    q = np.asarray(v) / np.linalg.norm(v)
    span = wing_spans(q[None])[0]
    np.testing.assert_allclose(span, Rotation.from_quat(q).as_matrix()[:, 1], atol=1e-12)
    assert np.linalg.norm(span) == pytest.approx(1.0)
