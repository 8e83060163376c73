"""Rasterising the model's silhouettes in a camera.

The body and head are tubes of convex elliptical cross-sections, so each slab between two
consecutive rings is convex and its image is the convex hull of the two projected rings:
a part's silhouette is the union of those hulls, filled with ``cv2.fillConvexPoly`` (not
anti-aliased, by kernels.fill_slabs: the same pixels, a part's hulls in one compiled
call). A wing is a planar simple polygon, filled with ``cv2.fillPoly``. Coordinates are
sub-pixel (fixed point, ``shift`` bits) and edges anti-aliased, so the result is a
coverage image 0..255 in which a pixel centre is the point (column, row).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .camera import Camera
from .kernels import fill_slabs, slab_hulls

__all__ = ["bounding_box", "fill_parts", "fill_projected", "render_rings"]

_SHIFT = 4
_SCALE = float(1 << _SHIFT)


def _fixed(points_px: np.ndarray, offset: np.ndarray) -> np.ndarray:
    return np.round((points_px - offset) * _SCALE).astype(np.int32)


def bounding_box(pixels: np.ndarray, camera: Camera, pad: int = 3) -> tuple[int, int, int, int]:
    """Integer box ``(x0, y0, x1, y1)`` (exclusive end) around pixels (..., 2), in the image."""
    p = pixels.reshape(-1, 2)
    if len(p) == 0:
        return 0, 0, 0, 0
    lo, hi = p.min(axis=0), p.max(axis=0)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):  # (NaN or inf among them)
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p) == 0:
            return 0, 0, 0, 0
        lo, hi = p.min(axis=0), p.max(axis=0)
    w, h = camera.width, camera.height
    return (int(min(max(math.floor(lo[0]) - pad, 0), w)),
            int(min(max(math.floor(lo[1]) - pad, 0), h)),
            int(min(max(math.ceil(hi[0]) + pad + 1, 0), w)),
            int(min(max(math.ceil(hi[1]) + pad + 1, 0), h)))


def render_rings(rings_world: np.ndarray, camera: Camera, out: np.ndarray, *,
                 box: tuple[int, int, int, int] | None = None, closed_outline: bool = False,
                 antialias: bool = True, supersample: int = 1) -> None:
    """Draw a part given by its world rings (n_u, n_v, 3) into ``out`` (uint8, coverage 255).

    ``box`` (x0, y0, x1, y1) is the image region that ``out`` covers (default: the whole
    image); ``closed_outline`` fills the first ring as one polygon (a wing).

    OpenCV fills every pixel a polygon's edge touches, which makes a silhouette about half
    a pixel too wide on each side. ``supersample=F`` draws at F times the resolution and
    averages back (coverage exact to 1/F^2, the widening down to 1/(2F) px): for images that
    must be geometrically right (synthetic ground truth).
    """
    Xc = camera.to_camera(rings_world)
    if np.any(Xc[..., 2] <= 0):
        return  # part behind or through the camera: nothing sensible to draw
    px = camera.project_camera(Xc)
    offset = np.zeros(2) if box is None else np.array(box[:2], dtype=float)
    if supersample > 1:
        f = int(supersample)
        big = np.zeros((out.shape[0] * f, out.shape[1] * f), np.uint8)
        _fill(big, _fixed((px - offset + 0.5) * f - 0.5, np.zeros(2)), closed_outline,
              cv2.LINE_8)
        small = cv2.resize(big, (out.shape[1], out.shape[0]), interpolation=cv2.INTER_AREA)
        np.maximum(out, small, out=out)
        return
    _fill(out, _fixed(px, offset), closed_outline, cv2.LINE_AA if antialias else cv2.LINE_8)


def fill_projected(rings_px: np.ndarray, out: np.ndarray, box: tuple[int, int, int, int], *,
                   closed_outline: bool = False, antialias: bool = False) -> None:
    """:func:`render_rings` of rings already projected (n_u, n_v, 2), in front of the
    camera: what registration and the shape fit, which have projected the points, draw."""
    _fill(out, _fixed(rings_px, np.array(box[:2], dtype=float)), closed_outline,
          cv2.LINE_AA if antialias else cv2.LINE_8)


def fill_parts(points_px: np.ndarray, out: np.ndarray, origin, layout) -> None:
    """:func:`fill_projected` (not anti-aliased) of several parts' projected rings, stacked
    one part after another in ``points_px`` (P, 2): each of ``layout``'s ``((n_u, n_v),
    closed_outline)`` in turn, into ``out`` whose first pixel is the image's ``origin``
    (x, y). What registration draws of a part group, in one call."""
    fixed = _fixed(points_px, np.asarray(origin, dtype=float))
    at = 0
    for shape, closed in layout:
        n = shape[0] * shape[1]
        _fill(out, fixed[at:at + n].reshape(tuple(shape) + (2,)), closed, cv2.LINE_8)
        at += n


def _fill(out: np.ndarray, fixed: np.ndarray, closed_outline: bool, line: int) -> None:
    if closed_outline:
        cv2.fillPoly(out, [fixed[0]], 255, line, _SHIFT)
        return
    if line == cv2.LINE_8 and out.flags.c_contiguous:
        # the same pixels as the hulls' cv2.fillConvexPoly below, in one compiled call
        fill_slabs(out, np.ascontiguousarray(fixed), _SHIFT)
        return
    hulls, starts = slab_hulls(np.ascontiguousarray(fixed))
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        cv2.fillConvexPoly(out, hulls[a:b], 255, line, _SHIFT)
