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
model point, in millimetres. The per-point work (occluding contour, edge search) is
compiled (flytrack.kernels) and done for every camera and part in one batch; the Python
loops are over cameras and the three part groups only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Camera, mm_per_px_at
from .kernels import (
    gate,
    occluding_points_blocks,
    pluecker_rays,
    point_ray_residuals,
    search_edges,
)
from .model import FlyModel, rotation_matrices
from .render import fill_parts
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
    # an edge found this close to the image's border is where the view cuts the fly, not
    # the fly's outline: not matched
    border_px: float = 2.0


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
    """Point-to-ray residual vectors (S, M, 3) in mm of the correspondences at poses (S, 15)
    (Eq. 14, compiled: the filter asks it for every sigma point at every iteration)."""
    return point_ray_residuals(np.ascontiguousarray(np.atleast_2d(poses), dtype=float),
                               corr.group.astype(np.int64), np.ascontiguousarray(corr.local),
                               np.ascontiguousarray(corr.n), np.ascontiguousarray(corr.m),
                               model.hinges["left_wing"], model.hinges["right_wing"])


@dataclass
class _PoseGeometry:
    """A pose's model geometry in the world, computed once for every camera."""

    local: dict  # group -> (P, 3) points in the group's frame
    world: dict  # group -> (P, 3)
    rings: dict  # part -> (n_u, n_v, 3)


def _group_points(model: FlyModel) -> dict:
    """Each group's model points (P, 3) in its own frame."""
    return model.derived("group points", lambda: {
        "body": np.vstack([model.parts[p].points for p in GROUPS["body"]]),
        "left_wing": model.parts["left_wing"].points[:-1],  # the outline, not its centre
        "right_wing": model.parts["right_wing"].points[:-1]})


def _group_layout(model: FlyModel, groups: tuple[str, ...]) -> list:
    """Per group of ``groups``, each of its parts' ring shape ``(n_u, n_v)`` and whether it
    is a closed outline, in the order :func:`_pose_geometry` stacks their points."""
    return model.derived(("group layout", groups), lambda: [
        [(model.parts[p].rings.shape[:2], model.parts[p].closed_outline) for p in GROUPS[g]]
        for g in groups])


def _pose_geometry(model: FlyModel, pose: np.ndarray) -> _PoseGeometry:
    local = _group_points(model)
    world = {"body": model.transform(pose, "body", local["body"]),
             "left_wing": model.transform(pose, "left_wing", local["left_wing"]),
             "right_wing": model.transform(pose, "right_wing", local["right_wing"])}
    n_b = len(model.parts["body"].points)
    rings = {"body": world["body"][:n_b].reshape(model.parts["body"].rings.shape),
             "head": world["body"][n_b:].reshape(model.parts["head"].rings.shape),
             "left_wing": world["left_wing"][None], "right_wing": world["right_wing"][None]}
    return _PoseGeometry(local, world, rings)


@dataclass
class _Atlas:
    """One frame's target masks of every camera tiled side by side, so that the edges of
    every camera and part are searched in one call.

    ``image`` (H, W, 2) float32: body and foreground masks (blurred); ``eroded`` (H, W)
    bool: the eroded body; per camera (int) ``origin`` (x, y) of its tile in the atlas,
    ``box`` (x0, y0) of its tile in its image and ``size`` (w, h), and its ``search``
    length. A search reads its own tile only: beyond it the mask is 0, as beyond the
    camera's own mask.
    """

    image: np.ndarray
    eroded: np.ndarray
    origin: np.ndarray
    box: np.ndarray
    size: np.ndarray
    search: np.ndarray

    @staticmethod
    def build(targets) -> _Atlas:
        n = len(targets)
        origin = np.zeros((n, 2), np.int64)
        box = np.zeros((n, 2), np.int64)
        size = np.zeros((n, 2), np.int64)
        search = np.zeros(n)
        x = 0
        for c, t in enumerate(targets):
            if t is None:
                continue
            h, w = t.fg.shape
            origin[c] = (x, 0)
            box[c] = t.box[:2]
            size[c] = (w, h)
            search[c] = t.search
            x += w + 1
        H = int(size[:, 1].max()) if n else 1
        image = np.zeros((H, max(x, 1), 2), np.float32)
        eroded = np.zeros((H, max(x, 1)), bool)
        for c, t in enumerate(targets):
            if t is None:
                continue
            (ox, _), (w, h) = origin[c], size[c]
            image[:h, ox:ox + w, 0] = t.body
            image[:h, ox:ox + w, 1] = t.fg
            eroded[:h, ox:ox + w] = t.body_bool
        return _Atlas(image, eroded, origin, box, size, search)


def _atlas(targets) -> _Atlas:
    """The atlas of a frame's targets, made once per :class:`FrameTargets`."""
    found = getattr(targets, "atlas", None)
    if found is None:
        found = _Atlas.build(targets)
        if isinstance(targets, FrameTargets):
            targets.atlas = found
    return found


def _over_body(atlas: _Atlas, px: np.ndarray, cam: np.ndarray) -> np.ndarray:
    """True where pixels (K, 2) of camera ``cam`` fall on the eroded body of that view."""
    q = np.round(px - atlas.box[cam]).astype(np.int64)
    inb = np.all((q >= 0) & (q < atlas.size[cam]), axis=1)
    out = np.zeros(len(q), bool)
    a = q[inb] + atlas.origin[cam[inb]]
    out[inb] = atlas.eroded[a[:, 1], a[:, 0]]
    return out


@dataclass
class _Candidates:
    """Model points to be matched: part ``group``, ``local`` point in the part's frame,
    ``world`` point, camera ``cam``, projection ``start`` and outward ``normal`` (pixels),
    ``depth`` in that camera."""

    group: np.ndarray
    local: np.ndarray
    world: np.ndarray
    cam: np.ndarray
    start: np.ndarray
    normal: np.ndarray
    depth: np.ndarray

    @staticmethod
    def concatenate(items: list) -> _Candidates | None:
        items = [c for c in items if c is not None and len(c.group)]
        if not items:
            return None
        return _Candidates(*(np.concatenate([getattr(c, f) for c in items])
                             for f in _Candidates.__dataclass_fields__))


def _match(cands: _Candidates | None, cameras: list[Camera], targets,
           cfg: RegisterConfig) -> Correspondences:
    """Search the edge of every candidate in its view (body points in the body mask, wing
    points in the foreground mask), gate per camera and part, and make the rays (Eq. 13):
    one batch for every camera and part."""
    if cands is None:
        return Correspondences.empty()
    atlas = _atlas(targets)
    wing = cands.group != GROUP_INDEX["body"]
    offset = search_edges(atlas.image, atlas.origin[cands.cam], atlas.size[cands.cam],
                          cands.start - atlas.box[cands.cam], cands.normal,
                          wing.astype(np.int64), atlas.search[cands.cam], float(cfg.step_px))
    good = np.isfinite(offset)
    if wing.any():
        good[wing] &= ~_over_body(atlas, cands.start[wing], cands.cam[wing])
    if cfg.border_px > 0:
        size = np.array([(c.width, c.height) for c in cameras], float)[cands.cam]
        found = cands.start + np.where(good, offset, 0.0)[:, None] * cands.normal
        good &= np.all((found > cfg.border_px - 0.5) & (found < size - 0.5 - cfg.border_px),
                       axis=1)
    # the robust gate: offsets far from their camera and part's median are another object's
    good = gate(offset, cands.cam * len(GROUPS) + cands.group, good,
                len(targets) * len(GROUPS), float(cfg.min_gate_px), float(cfg.outlier_mad))
    idx = np.flatnonzero(good)
    if idx.size == 0:
        return Correspondences.empty()
    cam = cands.cam[idx]
    start, nrm, off = cands.start[idx], cands.normal[idx], offset[idx]
    edge = start + off[:, None] * nrm
    ideal = edge.copy()
    for c in np.flatnonzero([bool(c.dist) for c in cameras]):
        sel = cam == c
        if sel.any():
            ideal[sel] = cameras[c].undistort(edge[sel])
    mm = mm_per_px_at(np.array([c.K for c in cameras])[cam], ideal, cands.depth[idx])
    back = np.array([c.back_projection for c in cameras])
    n, m = pluecker_rays(ideal, cam, back, np.array([c.center for c in cameras]))
    return Correspondences(group=cands.group[idx], local=cands.local[idx], n=n, m=m,
                           camera=cam, mm_per_px=mm, offset_px=off, model_px=start,
                           edge_px=edge, normal_px=nrm)


def _rendered_candidates(model: FlyModel, geo: _PoseGeometry, cameras: list[Camera], targets,
                         groups: list[str], cfg: RegisterConfig) -> _Candidates | None:
    """The model points of each part group on its occluding contour in each view, with the
    contour's outward normals: each group's silhouette rendered, its outer boundary made a
    closed B-spline, the outermost model point kept per boundary sample (compiled, every
    view and group in one call)."""
    local = np.concatenate([geo.local[g] for g in groups])
    world = np.concatenate([geo.world[g] for g in groups])
    sizes = [len(geo.local[g]) for g in groups]
    first = np.r_[0, np.cumsum(sizes)]
    layout = _group_layout(model, tuple(groups))
    pxs, depths, contours, signs, owner, point_start, point_count, boxes, block = (
        [] for _ in range(9))
    for c, (cam, tgt) in enumerate(zip(cameras, targets, strict=True)):
        if tgt is None:
            continue
        Xc = cam.to_camera(world)
        px = cam.project_camera(Xc)
        base = sum(len(p) for p in pxs)
        pxs.append(px)
        depths.append(Xc[:, 2])
        # every group's nearest depth (NaNs left out) and pixel bounds at once
        near = np.fmin.reduceat(Xc[:, 2], first[:-1])
        los = np.floor(np.minimum.reduceat(px, first[:-1], axis=0)).astype(int) - 3
        his = np.ceil(np.maximum.reduceat(px, first[:-1], axis=0)).astype(int) + 4
        for gi in range(len(groups)):
            if near[gi] <= 0:  # some of it behind the camera
                continue
            lo, hi = los[gi], his[gi]
            w, h = hi - lo
            if w <= 0 or h <= 0 or w * h > 4 * cam.width * cam.height:
                continue
            sil = np.zeros((h, w), np.uint8)
            fill_parts(px[first[gi]:first[gi + 1]], sil, lo, layout[gi])
            found, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            found = [f[:, 0, :] for f in found if len(f) >= 4]
            if not found:
                continue
            b = len(point_start)
            for f in found:
                contours.append(f)
                # an outer contour's orientation (the sign of its area) says on which side
                # of the direction of travel its outside lies
                signs.append(1.0 if cv2.contourArea(f, oriented=True) > 0 else -1.0)
                owner.append(b)
            point_start.append(base + first[gi])
            point_count.append(sizes[gi])
            boxes.append((w, h))
            block.append((c, gi, lo))
    if not block:
        return None
    px_all = np.vstack(pxs)
    # each block's points relative to its own box
    rel = px_all.copy()
    for (_, _, lo), p0, n in zip(block, point_start, point_count, strict=True):
        rel[p0:p0 + n] -= lo
    starts = np.r_[0, np.cumsum([len(f) for f in contours])].astype(np.int64)
    idx, normals, blk = occluding_points_blocks(
        np.vstack(contours).astype(np.int64), starts, np.array(signs), np.array(owner, np.int64),
        np.array(point_start, np.int64), np.array(point_count, np.int64),
        np.array(boxes, np.int64), rel, max(1, int(round(cfg.spline_spacing_px))),
        float(cfg.on_contour_px), int(cfg.max_points_per_group))
    if idx.size == 0:
        return None
    cam_of = np.array([bk[0] for bk in block])[blk]
    group_of = np.array([GROUP_INDEX[groups[bk[1]]] for bk in block])[blk]
    # the index within the camera's points, for the local and world point
    within = idx - np.array([p0 - first[bk[1]] for bk, p0 in zip(block, point_start,
                                                                  strict=True)])[blk]
    return _Candidates(group_of, local[within], world[within], cam_of, px_all[idx], normals,
                       np.concatenate(depths)[idx])


@dataclass
class _Target:
    body: np.ndarray  # float32 0/1 over the box
    fg: np.ndarray
    body_bool: np.ndarray
    box: tuple[int, int, int, int]
    search: float = 15.0  # search length along the normals in this view, px


class FrameTargets(list):
    """The targets of one frame (one per camera, or None) and, once made, their atlas."""

    atlas = None


@dataclass
class RawTarget:
    """One view's segmentation as the targets need it, compact (to pass between
    processes): the search box ``box`` (x0, y0, x1, y1) in the image, the segmentation's
    own box ``inner`` in it, the search length and the foreground and body masks of the
    inner box as packed bits."""

    box: tuple[int, int, int, int]
    inner: tuple[int, int, int, int]
    search: float
    fg_bits: np.ndarray
    body_bits: np.ndarray


def raw_targets(segs: list[Segmentation], *, search_px: float,
                search_fraction: float = 0.12) -> list[RawTarget | None]:
    """The first half of :func:`prepare_targets`: boxes and search lengths, masks packed."""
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
        out.append(RawTarget((X0, Y0, X1, Y1), (x0 - X0, y0 - Y0, x1 - X0, y1 - Y0), search,
                             np.packbits(s.foreground, axis=None),
                             np.packbits(s.body, axis=None)))
    return out


def finish_targets(raws: list[RawTarget | None]) -> FrameTargets:
    """The second half of :func:`prepare_targets`: the float masks, blurred."""
    out = []
    for r in raws:
        if r is None:
            out.append(None)
            continue
        X0, Y0, X1, Y1 = r.box
        x0, y0, x1, y1 = r.inner
        n = (y1 - y0) * (x1 - x0)
        fg = np.zeros((Y1 - Y0, X1 - X0), np.float32)
        body = np.zeros_like(fg)
        fg[y0:y1, x0:x1] = np.unpackbits(r.fg_bits, count=n).reshape(y1 - y0, x1 - x0)
        body[y0:y1, x0:x1] = np.unpackbits(r.body_bits, count=n).reshape(y1 - y0, x1 - x0)
        eroded = cv2.erode(body.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        # a light blur makes the binary masks' edges sub-pixel (their 0.5 level lies
        # between the last pixel in and the first out, whatever the edge's direction)
        fg = cv2.GaussianBlur(fg, (0, 0), 0.8)
        body = cv2.GaussianBlur(body, (0, 0), 0.8)
        out.append(_Target(body, fg, eroded, r.box, r.search))
    return FrameTargets(out)


def prepare_targets(segs: list[Segmentation], *, search_px: float,
                    search_fraction: float = 0.12) -> FrameTargets:
    """Float masks (with a margin for the search) of each camera's segmentation.

    The search length of a view is ``search_px`` or ``search_fraction`` of the fly's image
    (the larger side of its foreground's box), whichever is longer: a wing's motion
    between frames, in pixels, grows with the fly's size in the image.
    """
    return finish_targets(raw_targets(segs, search_px=search_px,
                                      search_fraction=search_fraction))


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
    this pose (:func:`research`) instead of found anew. The body's occluding contour
    slides over its surface as it turns, so the body is always found anew.
    """
    cfg = cfg or RegisterConfig()
    pose = np.asarray(pose, float)
    geo = _pose_geometry(model, pose)
    items = []
    reuse = reuse_wings is not None and len(reuse_wings)
    if reuse:
        wings = reuse_wings.select(reuse_wings.group != GROUP_INDEX["body"])
        items.append(_research_candidates(model, pose, cameras, targets, wings))
    groups = ["body"] if reuse else list(GROUPS)
    items.append(_rendered_candidates(model, geo, cameras, targets, groups, cfg))
    return _match(_Candidates.concatenate(items), cameras, targets, cfg)


def _research_candidates(model: FlyModel, pose: np.ndarray, cameras: list[Camera], targets,
                         corr: Correspondences) -> _Candidates | None:
    """The points of ``corr`` at ``pose``, projected, with their previous normals."""
    if not len(corr):
        return None
    keep = np.array([t is not None for t in targets], bool)[corr.camera]
    if not keep.all():
        corr = corr.select(keep)
    if not len(corr):
        return None
    X = world_points(model, pose[None], corr.group, corr.local)[0]
    px = np.empty((len(corr), 2))
    depth = np.empty(len(corr))
    for c in np.unique(corr.camera):
        sel = corr.camera == c
        Xc = cameras[c].to_camera(X[sel])
        px[sel] = cameras[c].project_camera(Xc)
        depth[sel] = Xc[:, 2]
    return _Candidates(corr.group, corr.local, X, corr.camera, px, corr.normal_px, depth)


def research(model: FlyModel, pose: np.ndarray, cameras: list[Camera], targets,
             corr: Correspondences, cfg: RegisterConfig | None = None) -> Correspondences:
    """The same model points as ``corr``, their edges searched again from ``pose``.

    The cheap half of :func:`register`: no rendering or contour; each point's projection
    at the new pose is searched along its previous normal. Between two full registrations
    the occluding contour's points barely change, so this is what an ICP iteration needs.
    """
    cfg = cfg or RegisterConfig()
    cands = _research_candidates(model, np.asarray(pose, float), cameras, targets, corr)
    return _match(cands, cameras, targets, cfg)
