"""Model registration: silhouette edge correspondences as (3D model point, Pluecker ray).

As the paper's "Model registration" (Fig. 7) and DESIGN.md: for a pose and one frame's
masks, per camera and part group (body + head, left wing, right wing):

1. render the group's silhouette from its projected mesh and take its outer boundary;
2. keep the model points that project onto that boundary (the occluding contour);
3. make the boundary the control polygon of a closed cubic B-spline, for smooth normals;
4. search along each normal in the segmented image (body points in the body mask, wing
   points in the foreground mask) for the nearest edge, sub-pixel, within a gate;
5. make the Pluecker ray of each edge pixel (Eq. 13).

The residual of a correspondence is ``X x n - m`` (Eq. 14): the vector from the ray to the
model point, in millimetres. Everything is vectorised over points; the loops are over
cameras and the three part groups only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Camera, point_ray_residual
from .model import FlyModel, rotation_matrices
from .render import render_rings
from .segment import Segmentation

__all__ = ["GROUPS", "Correspondences", "RegisterConfig", "frame_targets", "register", "research",
           "residuals"]

#: part groups registered together, and which model parts draw each
GROUPS = {"body": ("body", "head"), "left_wing": ("left_wing",), "right_wing": ("right_wing",)}
GROUP_INDEX = {g: i for i, g in enumerate(GROUPS)}


@dataclass(frozen=True)
class RegisterConfig:
    """Options of the registration. Lengths in pixels unless said otherwise."""

    search_px: float = 15.0  # at least; more for a fly that is large in the image:
    search_fraction: float = 0.12  # of the size of the fly's image (its foreground box)
    step_px: float = 1.0
    on_contour_px: float = 0.9
    max_points_per_group: int = 120
    outlier_mad: float = 3.0
    min_gate_px: float = 2.0
    spline_spacing_px: float = 3.0


@dataclass
class Correspondences:
    """Model points matched to viewing rays of silhouette edges (M of them).

    ``group``: 0 body (body frame), 1 left wing, 2 right wing (wing frames); ``local``: the
    model point in its part frame; ``n``, ``m``: Pluecker coordinates of the edge's ray;
    ``camera``: index of the camera; ``mm_per_px``: size of one pixel at the point's depth;
    ``offset_px``: signed distance along the normal from the model's edge to the image's.
    """

    group: np.ndarray
    local: np.ndarray
    n: np.ndarray
    m: np.ndarray
    camera: np.ndarray
    mm_per_px: np.ndarray
    offset_px: np.ndarray
    model_px: np.ndarray
    edge_px: np.ndarray
    normal_px: np.ndarray

    def __len__(self) -> int:
        return len(self.group)

    @staticmethod
    def empty() -> Correspondences:
        z3 = np.zeros((0, 3))
        z2 = np.zeros((0, 2))
        zi = np.zeros(0, int)
        z = np.zeros(0)
        return Correspondences(zi, z3, z3, z3, zi, z, z, z2, z2, z2)

    @staticmethod
    def concatenate(items: list[Correspondences]) -> Correspondences:
        items = [c for c in items if len(c)]
        if not items:
            return Correspondences.empty()
        return Correspondences(*(np.concatenate([getattr(c, f) for c in items])
                                 for f in Correspondences.__dataclass_fields__))

    def select(self, keep: np.ndarray) -> Correspondences:
        return Correspondences(*(getattr(self, f)[keep]
                                 for f in Correspondences.__dataclass_fields__))

    def per_camera(self, n_cameras: int) -> np.ndarray:
        return np.bincount(self.camera, minlength=n_cameras)


def world_points(model: FlyModel, poses: np.ndarray, group: np.ndarray,
                 local: np.ndarray) -> np.ndarray:
    """World positions (S, M, 3) of M correspondence points for S poses (S, 15)."""
    T = poses[:, :3]
    R = rotation_matrices(poses[:, 3:].reshape(-1, 3, 4))  # one call: (S, 3, 3, 3)
    Rb = R[:, 0]
    X = np.broadcast_to(local, (len(poses),) + local.shape).copy()
    for g, side in ((1, "left_wing"), (2, "right_wing")):
        sel = group == g
        if sel.any():
            X[:, sel] = local[sel] @ np.swapaxes(R[:, g], 1, 2) + model.hinges[side]
    return X @ np.swapaxes(Rb, 1, 2) + T[:, None, :]


def residuals(model: FlyModel, poses: np.ndarray, corr: Correspondences) -> np.ndarray:
    """Point-to-ray residual vectors (S, M, 3) in mm of the correspondences at poses (S, 15)."""
    X = world_points(model, np.atleast_2d(poses), corr.group, corr.local)
    return point_ray_residual(X, corr.n[None], corr.m[None])


def _contour_normals(contour: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Normals of a closed contour from the closed uniform cubic B-spline it defines.

    The contour's pixels, taken every ``spacing`` pixels, are the control polygon of a
    closed uniform cubic B-spline; it is evaluated (position and tangent) at the parameter
    of every contour pixel. Returns the contour's pixels (K, 2) and unit normals (K, 2)
    pointing to the right of the direction of travel (the caller orients them outwards).
    """
    pts = contour.astype(float)
    k = len(pts)
    step = max(1, int(round(spacing)))
    ctrl = pts[::step]
    n = len(ctrl)
    if n < 4:
        d = np.roll(pts, -1, axis=0) - np.roll(pts, 1, axis=0)
    else:
        t = np.arange(k) / step  # parameter of each contour pixel, in control intervals
        i = np.floor(t).astype(int)
        u = (t - i)[:, None]
        # derivative of the uniform cubic B-spline basis on control points i-1 .. i+2
        b = np.concatenate([-(1 - u) ** 2 / 2, (3 * u * u - 4 * u) / 2,
                            (-3 * u * u + 2 * u + 1) / 2, u * u / 2], axis=1)
        idx = (i[:, None] + np.arange(-1, 3)[None, :]) % n
        d = np.einsum("kj,kjc->kc", b, ctrl[idx])
    nrm = np.column_stack([d[:, 1], -d[:, 0]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return pts, nrm


def _search_edges(mask: np.ndarray, start: np.ndarray, normal: np.ndarray, *,
                  search: float, step: float) -> np.ndarray:
    """Signed distance along ``normal`` from ``start`` (K, 2) to the nearest edge of ``mask``.

    The edge is where the mask, bilinearly interpolated, crosses 0.5 going from inside to
    outside along the outward normal. NaN where no such crossing is within ``search``.
    """
    s = np.arange(-search, search + step / 2, step, dtype=np.float32)
    pos = start[:, None, :] + s[None, :, None] * normal[:, None, :]
    mapx = pos[..., 0].astype(np.float32)
    mapy = pos[..., 1].astype(np.float32)
    prof = cv2.remap(mask, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0.0)
    a, b = prof[:, :-1], prof[:, 1:]
    cross = (a >= 0.5) & (b < 0.5)
    frac = np.where(cross, (a - 0.5) / np.maximum(a - b, 1e-6), 0.0)
    where = s[:-1][None, :] + frac * step
    dist = np.where(cross, np.abs(where), np.inf)
    j = np.argmin(dist, axis=1)
    out = where[np.arange(len(start)), j]
    out[~np.isfinite(dist[np.arange(len(start)), j])] = np.nan
    return out


@dataclass
class _PoseGeometry:
    """A pose's model geometry in the world, computed once for every camera."""

    local: dict  # group -> (P, 3) points in the group's frame
    world: dict  # group -> (P, 3)
    rings: dict  # part -> (n_u, n_v, 3)


def _pose_geometry(model: FlyModel, pose: np.ndarray) -> _PoseGeometry:
    local = {"body": np.vstack([model.parts[p].points for p in GROUPS["body"]]),
             "left_wing": model.parts["left_wing"].points[:-1],  # the outline, not its centre
             "right_wing": model.parts["right_wing"].points[:-1]}
    world = {"body": model.transform(pose, "body", local["body"]),
             "left_wing": model.transform(pose, "left_wing", local["left_wing"]),
             "right_wing": model.transform(pose, "right_wing", local["right_wing"])}
    n_b = len(model.parts["body"].points)
    rings = {"body": world["body"][:n_b].reshape(model.parts["body"].rings.shape),
             "head": world["body"][n_b:].reshape(model.parts["head"].rings.shape),
             "left_wing": world["left_wing"][None], "right_wing": world["right_wing"][None]}
    return _PoseGeometry(local, world, rings)


def _gate(offset: np.ndarray, cfg: RegisterConfig, ok: np.ndarray) -> np.ndarray:
    """Robust gate: offsets far from the group's median are another object's edges.

    Of the candidates ``ok``, True for offsets within ``outlier_mad`` robust sigmas (at
    least ``min_gate_px``) of the candidates' median.
    """
    if not ok.any():
        return ok
    med = np.median(offset[ok])
    mad = 1.4826 * np.median(np.abs(offset[ok] - med))
    with np.errstate(invalid="ignore"):
        return ok & (np.abs(offset - med) <= max(cfg.min_gate_px, cfg.outlier_mad * mad))


def _over(mask: np.ndarray, px: np.ndarray) -> np.ndarray:
    """True where pixels (K, 2) (box coordinates) fall on a True pixel of ``mask``."""
    q = np.round(px).astype(int)
    inb = (q[:, 0] >= 0) & (q[:, 0] < mask.shape[1]) & (q[:, 1] >= 0) & (q[:, 1] < mask.shape[0])
    out = np.zeros(len(q), bool)
    out[inb] = mask[q[inb, 1], q[inb, 0]]
    return out


def _register_group(model: FlyModel, geo: _PoseGeometry, camera: Camera, cam_index: int,
                    group: str, target: np.ndarray, target_box, exclude: np.ndarray | None,
                    cfg: RegisterConfig, mm_scale: float, search: float
                    ) -> Correspondences:
    parts = GROUPS[group]
    gi = GROUP_INDEX[group]
    # model points of the group, in the group's frame (body frame for body + head)
    local = geo.local[group]
    world = geo.world[group]
    if np.any(camera.depth(world) <= 0):
        return Correspondences.empty()
    px = camera.project(world)
    pad = int(np.ceil(search)) + 3
    x0 = int(np.floor(px[:, 0].min())) - pad
    y0 = int(np.floor(px[:, 1].min())) - pad
    x1 = int(np.ceil(px[:, 0].max())) + pad + 1
    y1 = int(np.ceil(px[:, 1].max())) + pad + 1
    w, h = x1 - x0, y1 - y0
    if w <= 0 or h <= 0 or w * h > 4 * camera.width * camera.height:
        return Correspondences.empty()
    sil = np.zeros((h, w), np.uint8)
    for p in parts:
        render_rings(geo.rings[p], camera, sil, box=(x0, y0, x1, y1),
                     closed_outline=model.parts[p].closed_outline, antialias=False)
    contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contours = [c[:, 0, :] for c in contours if len(c) >= 4]
    if not contours:
        return Correspondences.empty()
    samples, normals = [], []
    for c in contours:
        p_, n_ = _contour_normals(c, cfg.spline_spacing_px)
        samples.append(p_)
        normals.append(n_)
    samples = np.vstack(samples)
    normals = np.vstack(normals)
    # orient normals outwards: a step along it must leave the silhouette
    probe = np.round(samples + 2.0 * normals).astype(int)
    inside = np.zeros(len(probe), bool)
    ok = (probe[:, 0] >= 0) & (probe[:, 0] < w) & (probe[:, 1] >= 0) & (probe[:, 1] < h)
    inside[ok] = sil[probe[ok, 1], probe[ok, 0]] > 0
    normals[inside] *= -1
    # model points on the boundary: the nearest contour sample of each projected point, by
    # a distance transform whose labels name the nearest contour pixel
    rel = px - [x0, y0]
    line = np.full((h, w), 255, np.uint8)
    si = np.clip(np.round(samples).astype(int), 0, [w - 1, h - 1])
    line[si[:, 1], si[:, 0]] = 0
    _, labels = cv2.distanceTransformWithLabels(line, cv2.DIST_L2, 3,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    sample_of_label = np.zeros(labels.max() + 1, int)
    sample_of_label[labels[si[:, 1], si[:, 0]]] = np.arange(len(si))
    ri = np.clip(np.round(rel).astype(int), 0, [w - 1, h - 1])
    nearest = sample_of_label[labels[ri[:, 1], ri[:, 0]]]
    gap = rel - samples[nearest]
    dmin = np.linalg.norm(gap, axis=1)
    outward = np.sum(gap * normals[nearest], axis=1)
    on = np.flatnonzero(dmin <= cfg.on_contour_px + 0.5)
    if on.size == 0:
        return Correspondences.empty()
    # per contour sample, the outermost model point: the occluding contour's generator
    order = np.lexsort((-outward[on], nearest[on]))
    on = on[order]
    first = np.r_[True, np.diff(nearest[on]) != 0]
    on = on[first]
    on = on[outward[on] > -cfg.on_contour_px]
    if on.size == 0:
        return Correspondences.empty()
    if on.size > cfg.max_points_per_group:
        on = on[np.linspace(0, on.size - 1, cfg.max_points_per_group).round().astype(int)]
    start = px[on]
    nrm = normals[nearest[on]]
    tx0, ty0 = target_box[:2]
    offset = _search_edges(target, (start - [tx0, ty0]).astype(np.float32),
                           nrm.astype(np.float32), search=search, step=cfg.step_px)
    good = np.isfinite(offset)
    if exclude is not None and good.any():
        good &= ~_over(exclude, start - [tx0, ty0])  # wing points over the body's image
    if not good.any():
        return Correspondences.empty()
    good = _gate(offset, cfg, good)
    on, start, nrm, offset = on[good], start[good], nrm[good], offset[good]
    edge = start + offset[:, None] * nrm
    n, m = camera.rays(edge)
    depth = camera.depth(world[on])
    return Correspondences(
        group=np.full(len(on), gi), local=local[on], n=n, m=m,
        camera=np.full(len(on), cam_index), mm_per_px=depth * mm_scale, offset_px=offset,
        model_px=start, edge_px=edge, normal_px=nrm,
    )


@dataclass
class _Target:
    body: np.ndarray  # float32 0/1 over the box
    fg: np.ndarray
    body_bool: np.ndarray
    box: tuple[int, int, int, int]
    search: float = 15.0  # search length along the normals in this view, px


def prepare_targets(segs: list[Segmentation], *, search_px: float,
                    search_fraction: float = 0.12) -> list[_Target | None]:
    """Float masks (with a margin for the search) of each camera's segmentation.

    The search length of a view is ``search_px`` or ``search_fraction`` of the fly's image
    (the larger side of its foreground's box), whichever is longer: a wing's motion
    between frames, in pixels, grows with the fly's size in the image.
    """
    out = []
    for s in segs:
        if s.status in ("no_fly", "bad_frame") or not s.foreground.any():
            out.append(None)
            continue
        x0, y0, x1, y1 = s.box
        cols = np.flatnonzero(s.foreground.any(axis=0))
        rows = np.flatnonzero(s.foreground.any(axis=1))
        extent = max(cols[-1] - cols[0], rows[-1] - rows[0]) + 1
        search = max(float(search_px), search_fraction * extent)
        pad = int(np.ceil(search)) + 4
        h, w = s.image_shape
        X0, Y0 = max(x0 - pad, 0), max(y0 - pad, 0)
        X1, Y1 = min(x1 + pad, w), min(y1 + pad, h)
        fg = np.zeros((Y1 - Y0, X1 - X0), np.float32)
        body = np.zeros_like(fg)
        fg[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0] = s.foreground
        body[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0] = s.body
        eroded = cv2.erode(body.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        # a light blur makes the binary masks' edges sub-pixel (their 0.5 level lies
        # between the last pixel in and the first out, whatever the edge's direction)
        fg = cv2.GaussianBlur(fg, (0, 0), 0.8)
        body = cv2.GaussianBlur(body, (0, 0), 0.8)
        out.append(_Target(body, fg, eroded, (X0, Y0, X1, Y1), search))
    return out


def frame_targets(rec, index: int, *, search_px: float = RegisterConfig.search_px,
                  search_fraction: float = RegisterConfig.search_fraction
                  ) -> list[_Target | None]:
    """Targets of one frame of a recording on its own, segmented by fresh segmenters (the
    tracker keeps its segmenters from frame to frame instead)."""
    from .segment import make_segmenters

    segs = make_segmenters(rec)
    return prepare_targets([s(rec.frames[c][index]) for c, s in enumerate(segs)],
                           search_px=search_px, search_fraction=search_fraction)


def register(model: FlyModel, pose: np.ndarray, cameras: list[Camera], targets,
             cfg: RegisterConfig | None = None, *,
             reuse_wings: Correspondences | None = None) -> Correspondences:
    """All correspondences of a pose against prepared targets (one per camera, or None).

    ``reuse_wings``: earlier correspondences whose wing points are searched again from
    this pose (:func:`research`) instead of re-rendered. A wing is a planar outline, so its
    silhouette's points stay its outline's points as it moves; the body's occluding
    contour slides over its surface as it turns, so the body is always registered anew.
    """
    cfg = cfg or RegisterConfig()
    geo = _pose_geometry(model, np.asarray(pose, float))
    items = []
    groups = list(GROUPS)
    if reuse_wings is not None and len(reuse_wings):
        wings = reuse_wings.select(reuse_wings.group != GROUP_INDEX["body"])
        items.append(research(model, pose, cameras, targets, wings, cfg))
        groups = ["body"]
    for c, (cam, tgt) in enumerate(zip(cameras, targets, strict=True)):
        if tgt is None:
            continue
        scale = 1.0 / cam.K[0, 0]
        for group in groups:
            if group == "body":
                items.append(_register_group(model, geo, cam, c, group, tgt.body, tgt.box,
                                             None, cfg, scale, tgt.search))
            else:
                items.append(_register_group(model, geo, cam, c, group, tgt.fg, tgt.box,
                                             tgt.body_bool, cfg, scale, tgt.search))
    return Correspondences.concatenate(items)


def research(model: FlyModel, pose: np.ndarray, cameras: list[Camera], targets,
             corr: Correspondences, cfg: RegisterConfig | None = None) -> Correspondences:
    """The same model points as ``corr``, their edges searched again from ``pose``.

    The cheap half of :func:`register`: no rendering or contour; each point's projection
    at the new pose is searched along its previous normal. Between two full registrations
    the occluding contour's points barely change, so this is what an ICP iteration needs.
    """
    cfg = cfg or RegisterConfig()
    if not len(corr):
        return corr
    X = world_points(model, np.asarray(pose, float)[None], corr.group, corr.local)[0]
    items = []
    for c, (cam, tgt) in enumerate(zip(cameras, targets, strict=True)):
        sel_c = corr.camera == c
        if tgt is None or not sel_c.any():
            continue
        for g in range(len(GROUPS)):
            sel = np.flatnonzero(sel_c & (corr.group == g))
            if sel.size == 0:
                continue
            target = tgt.body if g == 0 else tgt.fg
            px = cam.project(X[sel])
            nrm = corr.normal_px[sel]
            tx0, ty0 = tgt.box[:2]
            offset = _search_edges(target, (px - [tx0, ty0]).astype(np.float32),
                                   nrm.astype(np.float32), search=tgt.search,
                                   step=cfg.step_px)
            good = np.isfinite(offset)
            if g != 0:
                good &= ~_over(tgt.body_bool, px - [tx0, ty0])
            good = _gate(offset, cfg, good)
            if not good.any():
                continue
            sel, px, nrm, offset = sel[good], px[good], nrm[good], offset[good]
            edge = px + offset[:, None] * nrm
            n, m = cam.rays(edge)
            items.append(Correspondences(
                group=corr.group[sel], local=corr.local[sel], n=n, m=m, camera=corr.camera[sel],
                mm_per_px=cam.depth(X[sel]) / cam.K[0, 0], offset_px=offset, model_px=px,
                edge_px=edge, normal_px=nrm))
    return Correspondences.concatenate(items)
