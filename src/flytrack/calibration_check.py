"""``flytrack calib check``: how well a recording's calibration explains its clicked points,
and a picture of the rig (camera centres, viewing directions, the triangulated points)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .camera import triangulate
from .io import Recording, atomic_path

__all__ = ["check_recording_calibration", "rig_figure"]


def rig_figure(cameras, points: np.ndarray | None = None):
    """A 3D matplotlib figure of camera centres and optical axes (and points)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6, 5.5))
    ax = fig.add_subplot(projection="3d")
    C = np.array([c.center for c in cameras])
    target = points.mean(0) if points is not None and len(points) else C.mean(0)
    reach = np.linalg.norm(C - target, axis=1).mean()
    for c in cameras:
        a = c.center + c.optical_axis * reach
        ax.plot(*np.stack([c.center, a]).T, color="0.4", lw=0.8)
        ax.scatter(*c.center, color="k", s=20)
        ax.text(*c.center, f" {c.name}", fontsize=8)
    if points is not None and len(points):
        ax.scatter(*points.T, color="#c0392b", s=8, label="triangulated init points")
        ax.legend(fontsize=8)
    for setter, i in ((ax.set_xlabel, 0), (ax.set_ylabel, 1), (ax.set_zlabel, 2)):
        setter("xyz"[i] + " (calibration units)", fontsize=8)
    ax.set_title("camera rig: centres and viewing directions", fontsize=9)
    return fig


def check_recording_calibration(rec: Recording, picture: str | Path) -> list[str]:
    """Lines of a per-camera reprojection report; writes the rig picture."""
    lines = []
    pts = None
    if rec.init_points is None:
        lines.append("no init points: nothing to reproject")
    else:
        names = list(rec.init_points)
        px = np.stack([rec.init_points[n] for n in names], axis=1)  # (C, P, 2)
        X, _ = triangulate(rec.cameras, px)
        pts = X[np.all(np.isfinite(X), axis=1)]
        lines.append(f"{'camera':10s} {'points':>6s} {'mean px':>8s} {'max px':>8s}")
        for c, cam in enumerate(rec.cameras):
            ok = np.all(np.isfinite(px[c]), axis=1) & np.all(np.isfinite(X), axis=1)
            if not ok.any():
                lines.append(f"{cam.name:10s} {0:6d} {'n/a':>8s} {'n/a':>8s}")
                continue
            e = np.linalg.norm(cam.project(X[ok]) - px[c][ok], axis=1)
            lines.append(f"{cam.name:10s} {int(ok.sum()):6d} {e.mean():8.2f} {e.max():8.2f}")
    fig = rig_figure(rec.cameras, pts)
    with atomic_path(Path(picture)) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return lines
