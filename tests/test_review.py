"""The review page in a real headless browser (Debian's chromium through Playwright), the
keyframes it writes, and re-tracking from them."""

from __future__ import annotations

import shutil
import socket
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flytrack.io import POSE_COLUMNS, load_recording, read_csv_columns
from flytrack.keyframes import read_keyframes
from flytrack.model import FlyModel
from flytrack.review import ReviewSession, make_server
from flytrack.track import track_recording
from flytrack.track_output import write_track

from helpers import run_cli

K = 8  # the frame corrected
N = 18


def _truth(rec_dir):
    cols = read_csv_columns(rec_dir / "truth.csv", POSE_COLUMNS, what="truth")
    return np.column_stack([cols[c] for c in POSE_COLUMNS[2:]])


def wing_error_deg(a, b, sl=slice(7, 11)):
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    return np.rad2deg((Rotation.from_quat(a[:, sl]).inv() * Rotation.from_quat(b[:, sl]))
                      .magnitude())


@pytest.fixture(scope="module")
def flipped_track(tmp_path_factory):
    """A synthetic recording (the model fly, so the tracker follows it) and a track of it
    whose left wing was turned over about its span at frame 0 and stays so."""
    from flytrack.synth import SynthConfig, synthesize

    base = tmp_path_factory.mktemp("review")
    rec_dir = base / "rec"
    synthesize(rec_dir, SynthConfig(fly="model", frames=N, size=160, fly_px=60.0, seed=5))
    rec = load_recording(rec_dir)
    truth = _truth(rec_dir)
    x0 = truth[0].copy()
    x0[7:11] = (Rotation.from_quat(x0[7:11]) * Rotation.from_rotvec([0, np.pi, 0])).as_quat()
    res = track_recording(rec, frames=range(0, N), anchors={0: x0})
    assert np.all(wing_error_deg(res.state, truth[res.frames]) > 120)  # turned over
    out = base / "track"
    write_track(res, out, options={"recording": str(rec_dir), "frames": f"0:{N}",
                                   "prior": "default", "init": "init points"})
    return rec_dir, out, truth


def _left_wing_clicks(rec, shape, x):
    """Pixels of the left wing's tip and of a point on its leading edge at state x."""
    model = FlyModel(shape)
    pts = model.parts["left_wing"].points
    lead = pts[pts[:, 0] > 0]
    edge = lead[np.argmin(np.abs(np.abs(lead[:, 1]) - 0.5 * shape.wing_length))]
    W = model.transform(x, "left_wing", np.stack([shape.wing_tip("left_wing"), edge]))
    return [cam.project(W) for cam in rec.cameras]


@pytest.fixture
def server(flipped_track, tmp_path):
    rec_dir, out, truth = flipped_track
    mine = tmp_path / "track"
    shutil.copytree(out, mine)
    session = ReviewSession(mine)
    srv = make_server(session, 0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{srv.server_port}/", session, truth
    srv.shutdown()
    srv.server_close()


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    assert exe, "chromium is needed for the browser tests (apt-get install -y chromium)"
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True,
                              args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture
def page(browser, server):
    url = server[0]
    pg = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors = []
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(url)
    pg.evaluate("window.review.ready")
    pg.wait_for_function("document.getElementById('view0').complete && "
                         "document.getElementById('view0').naturalWidth > 0")
    pg.errors = errors
    yield pg
    pg.close()


def _marker(pg) -> float:
    return pg.evaluate("(() => { const s = document.getElementById('plots').layout.shapes;"
                       " return s[s.length - 1].x0; })()")


def test_page_loads_without_console_errors(page):
    assert page.locator(".view").count() == 3
    assert page.locator("#plots .main-svg").count() > 0  # plotly drew
    assert page.text_content("#frame") == "0"
    page.wait_for_timeout(300)
    assert page.errors == []


def test_slider_and_keys_change_frame_and_marker(page):
    page.locator("#slider").fill("5")
    assert page.text_content("#frame") == "5"
    assert "/api/view/0/5.png" in page.get_attribute("#view0", "src")
    assert _marker(page) == 5
    page.keyboard.press("ArrowRight")
    assert page.text_content("#frame") == "6"
    assert _marker(page) == 6
    page.keyboard.press("PageDown")
    assert page.text_content("#frame") == "16"
    page.keyboard.press("ArrowLeft")
    assert page.text_content("#frame") == "15"
    assert page.text_content("#status").split(":")[0] in ("ok", "poor_fit")

    page.wait_for_function("document.getElementById('view2').naturalWidth > 0")
    assert page.errors == []


def test_a_flagged_frame_says_which_parts(page, server):
    _, session, _ = server
    kin = session.out / "kinematics.csv"
    lines = kin.read_text().splitlines()
    assert lines[0].endswith(",quality")
    row = lines[4].split(",")  # frame 3
    row[-1] = "body+left_wing"
    lines[4] = ",".join(row)
    row = lines[5].split(",")  # frame 4
    row[-1] = "ok"
    lines[5] = ",".join(row)
    kin.write_text("\n".join(lines) + "\n")
    session.load(session.out)
    page.reload()
    page.evaluate("window.review.ready")
    page.evaluate("window.review.setFrame(3)")
    assert page.evaluate("window.review.track().quality[3]") == "body+left_wing"
    assert page.text_content("#status").endswith(": body+left_wing")
    page.evaluate("window.review.setFrame(4)")
    assert ":" not in page.text_content("#status")
    assert page.errors == []


def _click_wing(page, session, truth, views=(0, 1)):
    rec = session.rec
    page.evaluate(f"window.review.setFrame({K})")
    page.select_option("#part", "left_wing")
    px = _left_wing_clicks(rec, session.poses.shape, truth[K])
    for c in views:
        cam = rec.cameras[c]
        box = page.locator(f"#view{c}").bounding_box()
        for u, v in px[c]:  # the tip, then the edge point
            page.locator(f"#view{c}").click(position={
                "x": (u + 0.5) / cam.width * box["width"],
                "y": (v + 0.5) / cam.height * box["height"]})
    page.click("#apply")
    page.wait_for_function("document.getElementById('message').textContent.includes('set')")


def test_clicked_wing_is_drawn_and_saved_as_keyframe(page, server):
    _, session, truth = server
    before = wing_error_deg(session.state(K), truth[K])[0]
    _click_wing(page, session, truth)
    assert "not saved" in page.text_content("#kfmark")
    assert wing_error_deg(session.state(K), truth[K])[0] < 10 < before  # drawn from it
    assert not session.keyframes_path.exists()
    page.click("#save")
    page.wait_for_function("document.getElementById('message').textContent"
                           ".includes('keyframe saved')")
    kfs = read_keyframes(session.keyframes_path)
    assert list(kfs) == [K] and kfs[K].parts == ("left_wing",)
    assert wing_error_deg(kfs[K].state, truth[K])[0] < 10
    # the body and the other wing are the track's
    row = session.index[K]
    np.testing.assert_allclose(kfs[K].state[:7], session.poses.state[row, :7], atol=1e-6)
    assert page.text_content("#kfmark") == "keyframe"
    assert page.errors == []


def test_one_view_is_not_enough(page, server):
    _, session, truth = server
    page.evaluate(f"window.review.setFrame({K})")
    page.select_option("#part", "left_wing")
    cam = session.rec.cameras[0]
    box = page.locator("#view0").bounding_box()
    page.locator("#view0").click(position={"x": box["width"] / 2, "y": box["height"] / 2})
    page.click("#apply")
    page.wait_for_function("document.getElementById('message').textContent.includes('view')")
    assert "two or more" in page.text_content("#message")
    assert cam.width > 0 and not session.pending


def test_retrack_button_fixes_the_turned_over_wing(page, server):
    _, session, truth = server
    _click_wing(page, session, truth, views=(0, 1, 2))
    page.click("#save")
    page.wait_for_function("document.getElementById('message').textContent"
                           ".includes('keyframe saved')")
    page.click("#retrack")
    page.wait_for_function("document.getElementById('message').textContent"
                           ".includes('re-tracked')", timeout=120_000)
    assert page.errors == []
    new = session.out
    assert new.name == "track-retrack1" and (new / "keyframes.csv").exists()
    st = session.poses.state
    after = wing_error_deg(st[K:], truth[session.poses.frames[K:]])
    assert after.max() < 10, after.round(1)
    # the corrected frame stays as corrected
    kf = read_keyframes(new / "keyframes.csv")[K]
    np.testing.assert_allclose(st[K], kf.state, atol=1e-6)
    # the page shows the new track
    assert str(new) in page.text_content("#where")


def _saved_keyframe(flipped_track, tmp_path):
    """A copy of the flipped track with frame K's left wing corrected and saved."""
    rec_dir, out, truth = flipped_track
    mine = tmp_path / "track"
    shutil.copytree(out, mine)
    session = ReviewSession(mine)
    px = _left_wing_clicks(session.rec, session.poses.shape, truth[K])
    clicks = {"tip": {c: px[c][0].tolist() for c in range(3)},
              "edge": {c: px[c][1].tolist() for c in range(3)}}
    session.correct(K, "left_wing", clicks)
    session.save(K)
    return rec_dir, mine, truth


def test_track_with_keyframes_from_the_command_line(flipped_track, tmp_path, capsys):
    rec_dir, mine, truth = _saved_keyframe(flipped_track, tmp_path)
    code, _, err = run_cli(["track", str(rec_dir), "-o", str(tmp_path / "again"),
                            "--keyframes", str(mine / "keyframes.csv")], capsys)
    assert code == 0, err
    cols = read_csv_columns(tmp_path / "again" / "pose.csv", POSE_COLUMNS, what="pose")
    st = np.column_stack([cols[c] for c in POSE_COLUMNS[2:]])
    frames = cols["frame"].astype(int)
    assert list(frames) == list(range(N))
    after = wing_error_deg(st[K:], truth[frames[K:]])
    assert after.max() < 10, after.round(1)
    np.testing.assert_allclose(st[K], read_keyframes(mine / "keyframes.csv")[K].state,
                               atol=1e-6)


def test_keyframe_errors_are_one_line(flipped_track, tmp_path, capsys):
    rec_dir, mine, _ = _saved_keyframe(flipped_track, tmp_path)
    text = (mine / "keyframes.csv").read_text().splitlines()
    bad_col = tmp_path / "bad_col.csv"
    bad_col.write_text("\n".join([text[0] + ",colour"] + [r + ",red" for r in text[1:]]))
    outside = tmp_path / "outside.csv"
    row = text[1].split(",")
    row[0] = "500"
    outside.write_text("\n".join([text[0], ",".join(row)]) + "\n")
    for path, words in ((bad_col, "unknown column 'colour'"),
                        (outside, "frame 500 is outside the recording")):
        code, _, err = run_cli(["track", str(rec_dir), "-o", str(tmp_path / "x"),
                                "--keyframes", str(path)], capsys)
        assert code == 2 and words in err and str(path) in err, err
        assert len(err.strip().splitlines()) == 1
        assert not (tmp_path / "x" / "pose.csv").exists()


def test_review_errors_are_one_line(flipped_track, tmp_path, capsys):
    code, _, err = run_cli(["review", str(tmp_path), "--no-browser"], capsys)
    assert code == 2 and "no track here" in err and len(err.strip().splitlines()) == 1
    _, out, _ = flipped_track
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code, _, err = run_cli(["review", str(out), "--no-browser", "--port", str(port)],
                               capsys)
    assert code == 2 and f"--port: cannot listen on 127.0.0.1:{port}" in err, err
    assert len(err.strip().splitlines()) == 1
