"""Pictures for people: contact sheets of a recording's views (the paper's Fig. 1B), the
kinematics of one flight in the layout of the paper's Fig. 13, and several flights on a
common wingbeat-normalised time axis (its Fig. 17). Headless (matplotlib's Agg), PNG and
PDF; right wing red, left wing blue, as the paper.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from .io import Recording, atomic_path

__all__ = ["compare_figure", "contact_sheet", "flight_figure", "write_contact_sheet",
           "write_figure"]

RIGHT, LEFT = "#c0392b", "#2563a8"
_WINGS = (("left", LEFT), ("right", RIGHT))


def contact_sheet(rec: Recording, frames: Sequence[int], *, tile: int = 256) -> np.ndarray:
    """One row per frame, one column per camera, each view ``tile`` px wide, uint8 gray."""
    rows = []
    for k in frames:
        tiles = []
        for c, cam in enumerate(rec.cameras):
            img = rec.frames[c][k].astype(np.float32) / rec.frames[c].max_value
            scale = tile / max(img.shape)
            small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            canvas = np.ones((tile, tile), np.float32)
            canvas[: small.shape[0], : small.shape[1]] = small
            view = (canvas * 255).astype(np.uint8)
            label = f"{cam.name}  frame {k}  {1e3 * k / rec.fps:.2f} ms"
            cv2.putText(view, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, 0, 1, cv2.LINE_AA)
            view[:, -1] = 255
            view[-1, :] = 255
            tiles.append(view)
        rows.append(np.hstack(tiles))
    return np.vstack(rows)


def write_contact_sheet(rec: Recording, frames: Sequence[int], path: str | Path, *,
                        tile: int = 256) -> Path:
    """Write :func:`contact_sheet` as a PNG (atomically) and return its path."""
    path = Path(path)
    img = contact_sheet(rec, frames, tile=tile)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp.with_suffix(".png")), img):
            raise OSError(f"{path}: could not write the contact sheet")
        tmp.with_suffix(".png").replace(tmp)
    return path


# -- kinematics figures ------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _chord_segment(shape, side: str, at: float = 0.65) -> np.ndarray:
    """Wing-frame (2, 3) trailing and leading edge points of the chord at ``at`` span."""
    from .model import WING_SIDES

    ol = np.asarray(shape.wing_outline, float)
    span = at * ol[:, 1].max()
    # where the closed outline polygon crosses y = span: the leading and trailing edges
    a, b = ol, np.roll(ol, -1, axis=0)
    cross = (a[:, 1] - span) * (b[:, 1] - span) <= 0
    f = (span - a[cross, 1]) / np.where(b[cross, 1] != a[cross, 1], b[cross, 1] - a[cross, 1],
                                        1.0)
    xs = a[cross, 0] + f * (b[cross, 0] - a[cross, 0])
    te, le = (xs.min(), xs.max()) if len(xs) >= 2 else (-0.3, 0.3)
    y = span * WING_SIDES[side]
    return np.array([[te, y, 0.0], [le, y, 0.0]])


def _snapshot_frames(strokes: list[dict], chosen, per_stroke: int) -> list[tuple[int, int]]:
    """(stroke number, frame) pairs: ``per_stroke`` frames across each chosen stroke."""
    left = [r for r in strokes if r["wing"] == "left"] or strokes
    numbers = sorted({int(r["stroke"]) for r in left})
    if not numbers:
        return []
    if chosen is None:
        chosen = sorted({numbers[0], numbers[len(numbers) // 2], numbers[-1]})
    out = []
    for r in left:
        if int(r["stroke"]) in chosen:
            fr = np.linspace(r["start_frame"], r["end_frame"], per_stroke).round().astype(int)
            out += [(int(r["stroke"]), int(f)) for f in fr]
    return out


def flight_figure(kin: dict, strokes: list[dict], state: np.ndarray | None = None,
                  shape=None, *, chosen_strokes=None, title: str = ""):
    """The paper's Fig. 13: 3D trajectory with wing chord snapshots, and time histories.

    ``kin``: kinematics columns; ``state``: the poses (N, 15) on the same frames (for the
    chords; without them only the trajectory is drawn); ``chosen_strokes``: stroke numbers
    to draw chords for (default the first, middle and last).
    """
    from .model import FlyModel, FlyShape

    plt = _pyplot()
    t_ms = 1e3 * np.asarray(kin["time_s"], float)
    frames = np.asarray(kin["frame"]).astype(int)
    fig = plt.figure(figsize=(7.2, 10.0))
    gs = fig.add_gridspec(7, 1, height_ratios=[3.2, 1, 1, 1, 1, 1, 1], hspace=0.12,
                          left=0.12, right=0.97, top=0.96, bottom=0.05)
    ax3 = fig.add_subplot(gs[0], projection="3d")
    pos = np.column_stack([np.asarray(kin[c], float) for c in ("x", "y", "z")])
    ax3.plot(pos[:, 0], pos[:, 1], pos[:, 2], color="0.2", lw=1.0, label="body centre")
    snaps = _snapshot_frames(strokes, chosen_strokes, 12)
    if state is not None and snaps:
        model = FlyModel(shape or FlyShape())
        idx = {int(f): i for i, f in enumerate(frames)}
        rows = [idx[f] for _, f in snaps if f in idx]
        poses = state[rows]
        good = np.all(np.isfinite(poses), axis=1)
        for side, color in _WINGS:
            seg = model.transform(poses[good], f"{side}_wing", _chord_segment(
                model.shape, f"{side}_wing"))
            for s_ in seg:
                ax3.plot(s_[:, 0], s_[:, 1], s_[:, 2], color=color, lw=0.9)
            if len(seg):
                ax3.scatter(seg[:, 1, 0], seg[:, 1, 1], seg[:, 1, 2], color=color, s=4,
                            label=f"{side} wing chord (dot: leading edge)")
        ends = np.stack([model.shape.tail, model.shape.head_tip])
        axis = model.transform(poses[good], "body", ends)
        for s_ in axis[:: max(1, len(axis) // 6)]:
            ax3.plot(s_[:, 0], s_[:, 1], s_[:, 2], color="0.45", lw=2.0, alpha=0.6)
        if len(axis):
            ax3.plot([], [], color="0.45", lw=2.0, alpha=0.6, label="body axis, tail to head")
    ax3.set_xlabel("x (mm)", fontsize=8)
    ax3.set_ylabel("y (mm)", fontsize=8)
    ax3.set_zlabel("z (mm)", fontsize=8)
    ax3.tick_params(labelsize=7)
    fin = np.all(np.isfinite(pos), axis=1)
    if fin.any():
        lo, hi = pos[fin].min(0), pos[fin].max(0)
        c, r = 0.5 * (lo + hi), 0.5 * max(float((hi - lo).max()), 1.0) + 0.5
        ax3.set_xlim(c[0] - r, c[0] + r)
        ax3.set_ylim(c[1] - r, c[1] + r)
        ax3.set_zlim(c[2] - r, c[2] + r)
    ax3.legend(fontsize=7, loc="upper left", bbox_to_anchor=(-0.32, 1.02), frameon=False)
    if title:
        ax3.text2D(1.0, 1.0, title, transform=ax3.transAxes, ha="right", va="top", fontsize=8)
    rows = [("stroke_deg", "stroke\nposition (deg)"), ("deviation_deg", "stroke\ndeviation (deg)"),
            ("aoa_deg", "angle of\nattack (deg)")]
    axes = [fig.add_subplot(gs[i + 1]) for i in range(6)]
    for ax in axes[1:]:
        ax.sharex(axes[0])
    down = [(1e3 * r["start_s"], 1e3 * r["ventral_reversal_s"]) for r in strokes
            if r["wing"] == "left"]
    for ax, (col, label) in zip(axes[:3], rows, strict=True):
        for side, color in _WINGS:
            ax.plot(t_ms, kin[f"{side}_{col}"], color=color, lw=0.9, label=f"{side} wing")
        ax.set_ylabel(label, fontsize=8)
    for ax, (col, label, color) in zip(axes[3:], [
            ("body_roll_deg", "body roll\n(deg)", "0.15"),
            ("body_pitch_deg", "body pitch\n(deg)", "0.15"),
            ("body_yaw_deg", "body yaw\n(deg)", "0.15")], strict=True):
        ax.plot(t_ms, kin[col], color=color, lw=0.9)
        ax.set_ylabel(label, fontsize=8)
    for ax in axes:
        for a, b in down:
            ax.axvspan(a, b, color="0.9", lw=0, zorder=0)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.25, lw=0.5)
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    axes[0].legend(fontsize=7, loc="upper right", ncol=2)
    if down:
        axes[1].text(0.01, 0.9, "grey: downstrokes (left wing)", transform=axes[1].transAxes,
                     fontsize=7, va="top")
    axes[-1].set_xlabel("time (ms)", fontsize=8)
    return fig


def _normalised_time(kin: dict, strokes: list[dict], n_ref: int = 3):
    """Time in wingbeats: 0 at the first stroke's start, ``n_ref`` at the end of stroke n_ref."""
    left = sorted((r for r in strokes if r["wing"] == "left"), key=lambda r: r["start_s"])
    if len(left) < n_ref:
        return None
    t0, t1 = left[0]["start_s"], left[n_ref - 1]["end_s"]
    return (np.asarray(kin["time_s"], float) - t0) / (t1 - t0) * n_ref


def compare_figure(flights: list[tuple[str, dict, list[dict]]], *, n_ref: int = 3):
    """The paper's Fig. 17: several flights' wing kinematics on a normalised time axis.

    Time is scaled per flight so that its first ``n_ref`` strokes take ``n_ref`` units
    (wingbeats); thin lines are the flights, bold the mean, the band one standard deviation.
    Flights with fewer than ``n_ref`` strokes are left out (their names are returned).
    """
    plt = _pyplot()
    grid = np.linspace(-0.5, 12.0, 1000)
    curves: dict[tuple[str, str], list[np.ndarray]] = {}
    skipped = []
    for name, kin, strokes in flights:
        tn = _normalised_time(kin, strokes, n_ref)
        if tn is None:
            skipped.append(name)
            continue
        for side, _ in _WINGS:
            for col in ("stroke_deg", "deviation_deg", "aoa_deg"):
                y = np.asarray(kin[f"{side}_{col}"], float)
                v = np.interp(grid, tn, y, left=np.nan, right=np.nan)
                # no interpolation across gaps: a grid point next to a NaN sample is NaN
                nan_t = tn[~np.isfinite(y)]
                if len(nan_t):
                    near = np.abs(grid[:, None] - nan_t[None, :]).min(axis=1)
                    v[near < np.median(np.diff(tn))] = np.nan
                curves.setdefault((side, col), []).append(v)
    fig, axes = plt.subplots(3, 1, figsize=(7.2, 6.4), sharex=True, constrained_layout=True)
    labels = {"stroke_deg": "stroke position (deg)", "deviation_deg": "stroke deviation (deg)",
              "aoa_deg": "angle of attack (deg)"}
    n = len(flights) - len(skipped)
    for ax, col in zip(axes, ("stroke_deg", "deviation_deg", "aoa_deg"), strict=True):
        for side, color in _WINGS:
            ys = curves.get((side, col), [])
            if not ys:
                continue
            Y = np.array(ys)
            for y in Y:
                ax.plot(grid, y, color=color, lw=0.4, alpha=0.35)
            with warnings.catch_warnings():  # all-NaN columns past a short flight's end
                warnings.simplefilter("ignore", RuntimeWarning)
                m, s = np.nanmean(Y, axis=0), np.nanstd(Y, axis=0)
            ax.fill_between(grid, m - s, m + s, color=color, alpha=0.2, lw=0)
            ax.plot(grid, m, color=color, lw=1.4, label=f"{side} wing, mean +- s.d.")
        ax.set_ylabel(labels[col], fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.25, lw=0.5)
        for k in range(1, n_ref + 1):
            ax.axvline(k, color="0.6", lw=0.5, ls=":")
    axes[0].legend(fontsize=7, loc="upper right")
    axes[0].set_title(f"{n} flights; time normalised so that the first {n_ref} strokes "
                      "take the same time", fontsize=9)
    axes[-1].set_xlabel("time (wingbeats from the first stroke)", fontsize=8)
    return fig, skipped


def write_figure(fig, stem: str | Path, *, formats=("png", "pdf"), dpi: int = 200
                 ) -> list[Path]:
    """Save a figure as ``stem.png`` and ``stem.pdf`` (atomically) and close it."""
    paths = []
    for fmt in formats:
        path = Path(f"{stem}.{fmt}")
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=fmt, dpi=dpi)
        paths.append(path)
    _pyplot().close(fig)
    return paths
