"""``flytrack review OUT``: a local web page to look at a track and correct it.

The page (``web/review.html``, served by Flask on 127.0.0.1 only) shows every view of the
current frame with the fitted model drawn on the recording's own frames, a frame slider
(arrow keys step one frame, page up/down ten), the kinematics plots (plotly.js, served from
the plotly package, nothing fetched from the internet) with the current frame marked and
the flagged frames shaded, and the frame's status and residual.

Correction: pick a part, click its landmarks (``keyframes.CLICKS``) in two or more views;
the part is set from the triangulated points and drawn at once; "save keyframe" adds the
frame to ``OUT/keyframes.csv``. "Re-track" tracks the recording again with the keyframes
as anchors into a new folder beside OUT (``OUT-retrack1``, ...; nothing is replaced) and
the page then shows that track.
"""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

import cv2
import numpy as np

from .errors import FlytrackError, InputError, RecordingError
from .keyframes import (
    CLICKS,
    PARTS_SET,
    Keyframe,
    correct_part,
    read_keyframes,
    triangulate_clicks,
    write_keyframes,
)

__all__ = ["ReviewSession", "make_app", "serve"]

WEB = Path(__file__).parent / "web"
_PLOTS = ("body_roll_deg", "body_pitch_deg", "body_yaw_deg", "left_stroke_deg",
          "right_stroke_deg", "left_deviation_deg", "right_deviation_deg", "left_aoa_deg",
          "right_aoa_deg")


class ReviewSession:
    """The track shown, the corrections not yet saved, and a re-track's progress."""

    def __init__(self, out: str | Path, recording=None):
        from .io import load_recording

        self.lock = threading.RLock()
        self.load(out)
        recording = recording or (self.meta.get("options") or {}).get("recording")
        if recording is None:
            raise InputError(f"{self.out}: the track does not say which recording it was "
                             "made from; pass --recording REC")
        self.rec = load_recording(recording)
        last = int(self.frames[-1])
        if last >= self.rec.n_frames:
            raise InputError(f"{self.rec.path}: has {self.rec.n_frames} frames, the track "
                             f"goes to frame {last}: not this track's recording?")
        self.job = {"running": False, "done": 0, "total": 0, "error": "", "output": ""}

    def load(self, out) -> None:
        """Read the track in folder ``out`` (pose.csv, track.h5, kinematics.csv)."""
        from .analysis import read_track_files
        from .io import read_csv_columns
        from .model import FlyModel

        out = Path(out)
        track = read_track_files(out)
        poses = track["poses"]
        kin_path = out / "kinematics.csv"
        kin = {}
        quality = {}
        if kin_path.exists():
            cols = read_csv_columns(kin_path, ("frame", *_PLOTS), what="kinematics",
                                    optional_text=("quality",))
            index = {int(f): i for i, f in enumerate(cols["frame"])}
            rows = [index.get(int(f)) for f in poses.frames]
            for c in _PLOTS:
                kin[c] = [None if i is None or not np.isfinite(cols[c][i]) else
                          round(float(cols[c][i]), 3) for i in rows]
            if "quality" in cols:
                quality = {int(f): cols["quality"][i] for f, i in zip(poses.frames, rows,
                                                                       strict=True)
                           if i is not None}
        with self.lock:
            self.out = out
            self.poses = poses
            self.frames = poses.frames
            self.index = {int(f): i for i, f in enumerate(poses.frames)}
            self.status = track["status"]
            self.residual = track["residual"]
            self.meta = track["meta"]
            self.kin = kin
            self.quality = quality  # frame -> ok, the flagged parts, predicted or lost
            self.model = FlyModel(poses.shape)
            self.pending: dict[int, Keyframe] = {}
            self.keyframes = self._read_keyframes()

    @property
    def keyframes_path(self) -> Path:
        return self.out / "keyframes.csv"

    def _read_keyframes(self) -> dict[int, Keyframe]:
        if not self.keyframes_path.exists():
            return {}
        return read_keyframes(self.keyframes_path)

    def state(self, k: int) -> np.ndarray:
        """The pose shown at frame k: an unsaved correction, a keyframe, or the track's."""
        with self.lock:
            if k in self.pending:
                return self.pending[k].state
            if k in self.keyframes:
                return self.keyframes[k].state
            return self.poses.state[self.index[k]]

    def check_frame(self, k: int) -> int:
        if k not in self.index:
            raise InputError(f"frame {k} is not in the track ({int(self.frames[0])}-"
                             f"{int(self.frames[-1])})")
        return k

    def summary(self) -> dict:
        """What the page needs to draw itself (JSON)."""
        with self.lock:
            frames = [int(f) for f in self.frames]
            return {
                "out": str(self.out), "recording": str(self.rec.path), "fps": self.rec.fps,
                "cameras": [{"name": c.name, "width": c.width, "height": c.height}
                            for c in self.rec.cameras],
                "frames": frames,
                "status": [self.status.get(f, "lost") for f in frames],
                "quality": [self.quality.get(f, "") for f in frames],
                "residual": [None if not np.isfinite(self.residual.get(f, np.nan))
                             else round(float(self.residual[f]), 3) for f in frames],
                "kinematics": self.kin, "keyframes": sorted(self.keyframes),
                "pending": sorted(self.pending), "clicks": CLICKS, "parts": list(PARTS_SET),
            }

    def view_png(self, c: int, k: int, *, overlay: bool = True) -> bytes:
        """PNG of camera c's frame k with the shown pose drawn (at least 384 px wide)."""
        from .overlay import draw_camera

        if not 0 <= c < len(self.rec.cameras):
            raise InputError(f"camera {c} out of range (0-{len(self.rec.cameras) - 1})")
        self.check_frame(k)
        cam = self.rec.cameras[c]
        x = self.state(k) if overlay else np.full(15, np.nan)
        img = draw_camera(self.rec, c, k, self.model, x, tile=max(cam.width, 384))
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise RecordingError(f"could not encode camera {c}'s frame {k}")
        return buf.tobytes()

    def correct(self, k: int, part: str, clicks: dict) -> dict:
        """Set ``part`` at frame k from clicked landmarks (not saved until ``save``)."""
        self.check_frame(k)
        if part not in PARTS_SET:
            raise InputError(f"part {part!r}: expected one of {', '.join(PARTS_SET)}")
        pts = triangulate_clicks(self.rec.cameras, clicks, part)
        with self.lock:
            base = self.state(k)
            x = correct_part(self.model, base, part, pts)
            before = self.pending.get(k) or self.keyframes.get(k)
            parts = tuple(p for p in PARTS_SET if p == part or (before and p in before.parts))
            self.pending[k] = Keyframe(k, x, parts)
        return {"frame": k, "parts": list(parts), "state": x.tolist()}

    def save(self, k: int) -> dict:
        """Add frame k's correction to OUT/keyframes.csv."""
        with self.lock:
            if k not in self.pending:
                raise InputError(f"frame {k} has no correction to save; click a part's "
                                 "landmarks first")
            kfs = dict(self.keyframes)
            kfs[k] = self.pending[k]
            write_keyframes(self.keyframes_path, kfs, self.rec.fps)
            self.keyframes = kfs
            del self.pending[k]
            return {"path": str(self.keyframes_path), "keyframes": sorted(kfs)}

    def discard(self, k: int) -> None:
        with self.lock:
            self.pending.pop(k, None)

    def retrack(self) -> dict:
        """Start tracking again from the keyframes, in a thread, into a new folder."""
        with self.lock:
            if self.job["running"]:
                raise InputError("a re-track is running already")
            if not self.keyframes:
                raise InputError("no keyframes saved yet: correct a frame and save it first")
            n = 1
            while (dest := self.out.parent / f"{self.out.name}-retrack{n}").exists():
                n += 1
            self.job = {"running": True, "done": 0, "total": 0, "error": "",
                        "output": str(dest)}
            options = self.meta.get("options") or {}
            keyframes = self.keyframes_path
            frames = options.get("frames")
        threading.Thread(target=self._retrack, args=(dest, keyframes, frames, options),
                         daemon=True).start()
        return {"output": str(dest)}

    def _retrack(self, dest: Path, keyframes: Path, frames, options: dict) -> None:
        from .cli import _run_track

        def progress(done, total):
            with self.lock:
                self.job.update(done=done, total=total)

        prior = options.get("prior", "default")
        try:
            _run_track(self.rec.path, dest, frames, [] if prior in ("default", "none") else
                       prior, prior == "none", False,
                       auto_init=options.get("init") == "auto" and
                       self.rec.init_points is not None,
                       keyframes=keyframes, progress=progress,
                       keep_turned_over=options.get("wing_rotation") == "as fitted",
                       fixed_wings=options.get("wing_outline") == "the model's",
                       one_way=options.get("wings") == "forward only",
                       no_span_search=options.get("span_search") == "off")
            shutil.copy2(keyframes, dest / "keyframes.csv")
            self.load(dest)
        except (FlytrackError, OSError) as exc:
            with self.lock:
                self.job["error"] = str(exc)
        finally:
            with self.lock:
                self.job["running"] = False


def make_app(session: ReviewSession):
    """The Flask application serving the review page of ``session``."""
    from flask import Flask, Response, jsonify, request, send_file, send_from_directory

    app = Flask(__name__, static_folder=None)

    def plotly_js() -> Path:
        import plotly

        return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"

    @app.errorhandler(FlytrackError)
    def _error(exc):
        return jsonify({"error": str(exc)}), 400

    @app.get("/")
    def index():
        return send_from_directory(WEB, "review.html")

    @app.get("/static/plotly.min.js")
    def plotly_file():
        return send_file(plotly_js(), mimetype="text/javascript")

    @app.get("/static/<path:name>")
    def static_file(name):
        return send_from_directory(WEB, name)

    @app.get("/api/track")
    def track():
        return jsonify(session.summary())

    @app.get("/api/view/<int:c>/<int:k>.png")
    def view(c, k):
        png = session.view_png(c, k, overlay=request.args.get("overlay", "1") != "0")
        return Response(png, mimetype="image/png", headers={"Cache-Control": "no-store"})

    def body() -> dict:
        data = request.get_json(silent=True)
        if not isinstance(data, dict) or not isinstance(data.get("frame"), int):
            raise InputError("expected a JSON object with an integer 'frame'")
        return data

    @app.post("/api/correct")
    def correct():
        d = body()
        return jsonify(session.correct(d["frame"], d.get("part", ""), d.get("clicks") or {}))

    @app.post("/api/keyframe")
    def keyframe():
        return jsonify(session.save(body()["frame"]))

    @app.post("/api/discard")
    def discard():
        session.discard(body()["frame"])
        return jsonify({"ok": True})

    @app.post("/api/retrack")
    def retrack():
        return jsonify(session.retrack())

    @app.get("/api/progress")
    def progress():
        with session.lock:
            return jsonify(dict(session.job))

    return app


def make_server(session: ReviewSession, port: int):
    """A threaded WSGI server for the page on 127.0.0.1:port (0: any free port); a one-line
    error when the port is taken."""
    import socket

    from werkzeug.serving import make_server as werkzeug_server

    # werkzeug prints its own advice and exits on a taken port: ask the system first
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            raise InputError(f"--port: cannot listen on 127.0.0.1:{port} ({exc.strerror}); "
                             "pass another --port") from None
    return werkzeug_server("127.0.0.1", port, make_app(session), threaded=True)


def serve(out, *, port: int = 8765, recording=None, open_browser: bool = True,
          echo=print) -> None:
    """Serve the review page of the track in ``out`` until interrupted."""
    session = ReviewSession(out, recording)
    server = make_server(session, port)
    url = f"http://127.0.0.1:{server.server_port}/"
    echo(f"reviewing {session.out} at {url} (Ctrl-C to stop)")
    if open_browser:
        import webbrowser

        threading.Timer(0.5, webbrowser.open, args=(url,)).start()
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
