"""Cameras: projection, Pluecker rays, triangulation, DLT, and real MultiCamSelfCal data."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flytrack.camera import (
    Camera,
    camera_from_projection,
    dlt_from_projection,
    estimate_projection,
    pixel_origin_matrix,
    point_ray_distance,
    projection_from_dlt,
    read_calibration,
    read_calibration_toml,
    read_dlt_csv,
    triangulate,
    write_calibration_toml,
    write_dlt_csv,
)
from flytrack.errors import CalibrationError, InputError

from helpers import DATA, look_at_camera, make_rig3

FLYDRA = DATA / "flydra_sample_calibration"
RIG3 = make_rig3()


def _read_key_values(path):
    out = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=")
            out[k.strip()] = float(v)
    return out


def flydra_camera(i):
    P = np.loadtxt(FLYDRA / f"camera{i}.Pmat.cal")
    pts = np.loadtxt(FLYDRA / f"cam{i}.points4cal.dat")
    cal = _read_key_values(FLYDRA / f"basename{i}.cal")
    return P, pts[:, :3], pts[:, 4:6], np.array([cal["C1"], cal["C2"], cal["C3"]])


def reprojection(P, X, x):
    Xh = np.column_stack([X, np.ones(len(X))]) @ P.T
    return np.linalg.norm(Xh[:, :2] / Xh[:, 2:] - x, axis=1)


# -- real data ---------------------------------------------------------------------------------
@pytest.mark.parametrize("i", [1, 2, 3])
def test_dlt_from_real_points_reprojects_as_well_as_the_given_P(i):
    P, X, x, _ = flydra_camera(i)
    given_err = reprojection(P, X, x).mean()
    P_est = estimate_projection(X, x)
    err = reprojection(P_est, X, x).mean()
    assert err <= given_err
    if i == 1:
        assert given_err == pytest.approx(1.49, abs=0.01)
        assert err < 0.8  # a normalised linear DLT reaches about 0.7 px here


@pytest.mark.parametrize("i", [1, 2, 3])
def test_decomposing_real_P_gives_a_camera_that_recomposes_it(i):
    P, _, _, C_file = flydra_camera(i)
    cam = camera_from_projection(P, 656, 491, f"cam{i}")
    assert np.linalg.det(cam.R) == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-9)
    assert cam.K[0, 0] > 0 and cam.K[1, 1] > 0
    assert np.linalg.norm(cam.center - C_file) < 0.1
    Pn = cam.P
    scale = P[2, 3] / Pn[2, 3]
    assert np.allclose(Pn * scale, P, rtol=1e-9, atol=1e-9 * np.abs(P).max())


def test_real_dlt_csv_round_trip_is_identical(tmp_path):
    L = np.stack([dlt_from_projection(flydra_camera(i)[0]) for i in (1, 2, 3)])
    path = tmp_path / "cal_dltCoefs.csv"
    write_dlt_csv(path, L)
    back = read_dlt_csv(path)
    assert np.array_equal(back, L)
    assert len(path.read_text().splitlines()) == 11


def test_real_calibration_reads_from_dlt_csv_and_reprojects(tmp_path):
    Ps = [flydra_camera(i)[0] for i in (1, 2, 3)]
    write_dlt_csv(tmp_path / "c.csv", np.stack([dlt_from_projection(P) for P in Ps]))
    cams = read_calibration(tmp_path / "c.csv", sizes=[(656, 491)] * 3)
    for i, cam in enumerate(cams, start=1):
        _, X, x, _ = flydra_camera(i)
        err_cam = np.linalg.norm(cam.project(X) - x, axis=1).mean()
        assert err_cam == pytest.approx(reprojection(Ps[i - 1], X, x).mean(), abs=1e-6)


# -- properties --------------------------------------------------------------------------------
finite = st.floats(-5.0, 5.0, allow_nan=False)
points = st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=20)


@given(points)
def test_project_then_triangulate_recovers_points(pts):
    X = np.array(pts)
    px = np.stack([c.project(X) for c in RIG3])
    Xt, err = triangulate(RIG3, px)
    assert np.allclose(Xt, X, atol=1e-6)
    assert np.all(err < 1e-6)


def test_triangulation_with_a_missing_view_and_a_point_in_one_view():
    X = np.array([[0.5, -0.3, 1.0], [0.0, 0.0, 0.0]])
    px = np.stack([c.project(X) for c in RIG3])
    px[0, 0] = np.nan  # point 0 missing in camera 1: two views remain
    px[1:, 1] = np.nan  # point 1 seen by camera 1 only
    Xt, err = triangulate(RIG3, px)
    assert np.allclose(Xt[0], X[0], atol=1e-6)
    assert np.all(np.isnan(Xt[1])) and np.isnan(err[1])


def test_triangulation_reports_reprojection_error_of_inconsistent_clicks():
    X = np.array([[0.0, 0.0, 0.0]])
    px = np.stack([c.project(X) for c in RIG3])
    px[0, 0, 0] += 6.0
    _, err = triangulate(RIG3, px)
    assert 1.0 < err[0] < 6.0


@given(st.tuples(finite, finite, finite), st.floats(-50, 50), st.floats(0, 511),
       st.floats(0, 479))
def test_points_on_a_pixel_ray_have_zero_distance(origin_shift, lam, u, v):
    cam = RIG3[1]
    n, m = cam.rays(np.array([u, v]))
    X = cam.center + (lam + 200.0) * n
    assert point_ray_distance(X, n, m) < 1e-9 * 200
    # and the ray's points project back onto the pixel
    assert np.allclose(cam.project(X), [u, v], atol=1e-6)
    # a point moved off the ray by d perpendicular has distance d
    perp = np.cross(n, np.array(origin_shift) + [1.0, 2.0, 3.0])
    perp /= np.linalg.norm(perp)
    assert point_ray_distance(X + 0.3 * perp, n, m) == pytest.approx(0.3, abs=1e-9)


def test_rays_vectorised_over_pixel_grids():
    cam = RIG3[0]
    px = np.random.default_rng(1).uniform(0, 400, (7, 5, 2))
    n, m = cam.rays(px)
    assert n.shape == m.shape == (7, 5, 3)
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0)
    assert np.allclose(np.sum(n * m, -1), 0.0, atol=1e-9)  # Pluecker: n . m = 0


quat = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1)


@given(quat, st.tuples(finite, finite, st.floats(100, 400)), st.floats(300, 5000),
       st.floats(0.9, 1.1), st.floats(-5, 5), st.floats(100, 700), st.floats(100, 500))
def test_dlt_and_camera_round_trip(q, t, f, aspect, skew, cx, cy):
    R = Rotation.from_quat(q).as_matrix()
    K = np.array([[f, skew, cx], [0.0, f * aspect, cy], [0.0, 0.0, 1.0]])
    cam = Camera(K, R, np.array(t), 800, 600)
    L = dlt_from_projection(cam.P)
    back = camera_from_projection(projection_from_dlt(L), 800, 600)
    assert np.allclose(back.K, cam.K, rtol=1e-7, atol=1e-6)
    assert np.allclose(back.R, cam.R, atol=1e-8)
    assert np.allclose(back.t, cam.t, rtol=1e-7, atol=1e-6)


@given(st.integers(0, 10_000))
def test_estimated_projection_is_exact_on_noise_free_points(seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-10, 10, (12, 3))
    cam = RIG3[seed % 3]
    P = estimate_projection(X, cam.project(X))
    assert np.allclose(P / P[2, 3], cam.P / cam.P[2, 3], rtol=1e-6, atol=1e-8)


def test_pixel_origin_bottom_left_is_dltdv_convention():
    F = pixel_origin_matrix("bottom-left", 480)
    # DLTdv (MATLAB, 1-based, y up): the top-left pixel centre is (1, 480)
    assert np.allclose(F @ [1.0, 480.0, 1.0], [0.0, 0.0, 1.0])
    assert np.allclose(F @ [1.0, 1.0, 1.0], [0.0, 479.0, 1.0])
    with pytest.raises(InputError, match="pixel_origin one of"):
        pixel_origin_matrix("centre", 480)


def test_bottom_left_dlt_file_gives_the_same_projection(tmp_path):
    F = pixel_origin_matrix("bottom-left", 480)
    Finv = np.linalg.inv(F)
    L = np.stack([dlt_from_projection(Finv @ c.P) for c in RIG3])
    write_dlt_csv(tmp_path / "bl.csv", L)
    cams = read_calibration(tmp_path / "bl.csv", sizes=[(512, 480)] * 3,
                            pixel_origin="bottom-left")
    X = np.array([[0.3, 0.2, -0.1]])
    for a, b in zip(cams, RIG3, strict=True):
        assert np.allclose(a.project(X), b.project(X), atol=1e-6)


# -- files and errors --------------------------------------------------------------------------
def test_calibration_toml_round_trip(tmp_path):
    write_calibration_toml(tmp_path / "calibration.toml", RIG3)
    back = read_calibration_toml(tmp_path / "calibration.toml")
    assert [c.name for c in back] == ["cam1", "cam2", "cam3"]
    for a, b in zip(back, RIG3, strict=True):
        assert np.array_equal(a.K, b.K) and np.array_equal(a.R, b.R)
        assert np.array_equal(a.t, b.t) and (a.width, a.height) == (b.width, b.height)


def test_calibration_toml_rejects_unknown_key(tmp_path):
    write_calibration_toml(tmp_path / "c.toml", RIG3)
    text = (tmp_path / "c.toml").read_text().replace("width =", "widht = 3\nwidth =", 1)
    (tmp_path / "c.toml").write_text(text)
    with pytest.raises(CalibrationError, match="unknown key 'widht'"):
        read_calibration_toml(tmp_path / "c.toml")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1,2\n" * 10, "expected 11 rows of DLT coefficients .* got 10 rows"),
        ("1,2\n" * 12, "got 12 rows"),
        ("1,2\n" * 10 + "1,abc\n", "expected numbers in DLT row 11"),
        ("1,2\n" * 10 + "1\n", "same number of columns"),
        ("1,nan\n" * 11, "finite DLT coefficients"),
    ],
)
def test_bad_dlt_files_name_the_file_and_the_problem(tmp_path, text, message):
    path = tmp_path / "bad_dlt.csv"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message) as info:
        read_dlt_csv(path)
    assert "bad_dlt.csv" in str(info.value)


def test_missing_dlt_file():
    with pytest.raises(CalibrationError, match="cannot read DLT file"):
        read_dlt_csv("/nonexistent/x.csv")


def test_camera_validation():
    with pytest.raises(CalibrationError, match="proper rotation"):
        Camera(np.eye(3), -np.eye(3), np.zeros(3), 10, 10)
    with pytest.raises(CalibrationError, match="fy positive"):
        Camera(np.diag([1.0, -1.0, 1.0]), np.eye(3), np.zeros(3), 10, 10)
    assert Camera(np.diag([-1.0, 1.0, 1.0]), np.eye(3), np.zeros(3), 10, 10).mirrored
    with pytest.raises(InputError, match=r"shape \(3,\), got shape \(2,\)"):
        Camera(np.eye(3), np.eye(3), np.zeros(2), 10, 10)
    with pytest.raises(CalibrationError, match="height a positive whole number"):
        Camera(np.eye(3), np.eye(3), np.zeros(3), 10, 0)


def test_too_few_or_degenerate_correspondences():
    X = np.random.default_rng(0).uniform(size=(5, 3))
    with pytest.raises(CalibrationError, match="at least 6"):
        estimate_projection(X, X[:, :2])
    Xp = np.random.default_rng(0).uniform(size=(20, 3))
    Xp[:, 2] = 0.0  # all points on a plane
    cam = look_at_camera([0, -100, 50])
    with pytest.raises(CalibrationError, match="general position"):
        estimate_projection(Xp, cam.project(Xp))


def test_a_mirrored_dlt_camera_sees_the_volume_in_front():
    """A view through a mirror (its DLT's left 3x3 block left-handed): the camera keeps the
    calibrated volume (the origin) in front, projects exactly as the DLT, and gives the
    pixel's true size there, though its K is far from a physical pinhole's."""
    cam = look_at_camera([0.0, -200.0, 30.0], size=(512, 512))
    flip = np.diag([-1.0, 1.0, 1.0])  # the image mirrored left-right about column 0
    P = flip @ cam.P
    P = P / P[2, 3]
    mirror = camera_from_projection(P, 512, 512, "m")
    assert mirror.mirrored and np.linalg.det(mirror.R) > 0
    X = np.random.default_rng(3).uniform(-2, 2, (20, 3))
    assert np.all(mirror.depth(X) > 0)
    assert np.allclose(mirror.project(X), (flip[:2, :2] @ cam.project(X).T).T, atol=1e-6)
    assert np.allclose(mirror.mm_per_px(X), cam.mm_per_px(X), rtol=1e-6)
    n, m = mirror.rays(mirror.project(X))
    assert np.allclose(point_ray_distance(X, n, m), 0.0, atol=1e-6)


@given(st.floats(-300.0, 300.0), st.floats(-300.0, 300.0))
def test_pixel_size_is_the_projections_local_scale(du, dv):
    """mm_per_px equals the inverse geometric mean of the projection's local scales
    (finite differences), also with the principal point far from the image."""
    K = np.array([[1500.0, 0.0, 255.5 + 20 * du], [0.0, 1400.0, 255.5 + 20 * dv], [0, 0, 1.0]])
    cam = Camera(K, np.eye(3), np.array([0.0, 0.0, 100.0]), 512, 512)
    X = np.array([0.3, -0.2, 1.0])
    J = np.stack([(cam.project(X + 1e-4 * e) - cam.project(X - 1e-4 * e)) / 2e-4
                  for e in np.eye(3)], axis=1)
    sv = np.linalg.svd(J, compute_uv=False)
    assert float(cam.mm_per_px(X)) == pytest.approx(1.0 / np.sqrt(sv[0] * sv[1]), rel=1e-5)
