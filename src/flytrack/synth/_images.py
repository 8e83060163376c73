"""Synthetic camera images: back-lit shadows of a fly, a pipette, vignetting and noise.

``I = B * prod(1 - (1 - tau_part) * coverage_part) + noise`` with a vignetted bright
background B that contains a static pipette, a dark opaque body (lighter towards its
outline, where the cuticle is thin), translucent wings (darker where they overlap, with
darker veins and base for an unlike fly), and thin legs. Motion blur averages the wings
over sub-samples of the shutter; the fly is defocused by its distance from each camera's
focal plane; the noise is shot-like (smaller in the dark).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from ..render import bounding_box, render_rings

__all__ = ["LABEL_BITS", "CameraLook", "Renderer", "background", "pipette_geometry"]

LABEL_BITS = {"body": 1, "left_wing": 2, "right_wing": 4, "legs": 8}
_SS = 4  # supersampling of the fly's silhouettes: geometrically exact edges
SIDES = ("left_wing", "right_wing")


@dataclass
class CameraLook:
    camera: Camera
    background: np.ndarray  # float32 (H, W), noiseless, pipette included
    focus_depth: float
    defocus_per_mm: float
    noise_scale: np.ndarray  # float32 (H, W): noise standard deviation at the background
    pipette: np.ndarray  # bool (H, W): where the pipette is in the image


def pipette_geometry(tip: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rings of a glass pipette (a tapered tube below its tip, along -up), world mm."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    e1 = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = e1 - (e1 @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    z = np.linspace(0.0, -20.0, 6)
    r = 0.22 + 0.03 * -z
    phi = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    cx = r[:, None] * np.cos(phi)
    cy = r[:, None] * np.sin(phi)
    zz = np.broadcast_to(z[:, None], (6, 16))
    return tip + cx[..., None] * e1 + cy[..., None] * e2 + zz[..., None] * up


def background(camera: Camera, rng: np.random.Generator,
               pipette_rings: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """A camera's noiseless background (float32) and its pipette mask (bool)."""
    h, w = camera.height, camera.width
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = w * rng.uniform(0.4, 0.6), h * rng.uniform(0.4, 0.6)
    r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.5 * max(h, w)) ** 2
    level = rng.uniform(0.78, 0.92)
    vign = rng.uniform(0.12, 0.25)
    grad = rng.uniform(-0.04, 0.04) * (xx / w - 0.5) + rng.uniform(-0.04, 0.04) * (yy / h - 0.5)
    bg = level * (1.0 - vign * r2 + grad)
    # the pipette: a translucent glass shadow with darker walls
    cov = np.zeros((h, w), np.uint8)
    if pipette_rings is not None:
        render_rings(pipette_rings, camera, cov)
    wall = cv2.morphologyEx(cov, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    wall = cv2.GaussianBlur(wall, (0, 0), 0.7)
    shadow = (1.0 - 0.2 * cov.astype(np.float32) / 255) * (
        1.0 - 0.45 * wall.astype(np.float32) / 255)
    return np.clip(bg * shadow, 0.0, 1.0).astype(np.float32), (cov > 0) | (wall > 0)


class Renderer:
    """Renders frames of one motion in one rig (vectorised over parts and sub-samples).

    ``motion`` has ``poses(t)`` (states at times, s) and ``leg_state(t)``; ``fly`` is a
    :class:`~flytrack.synth._fly.ModelFly` or :class:`~flytrack.synth._fly.UnlikeFly`.
    """

    def __init__(self, fps: float, fly, motion, looks: list[CameraLook],
                 rng: np.random.Generator, *, fly_px: float, motion_blur: bool = True,
                 defocus: bool = True, shutter_s: float = 50e-6, legs: bool = True,
                 fly_rng: np.random.Generator | None = None):
        self.fps, self.fly, self.motion, self.looks = fps, fly, motion, looks
        self.defocus, self.legs_on = defocus, legs
        ss = np.linspace(-0.5, 0.5, 5) if motion_blur else np.zeros(1)
        self.sub = ss * shutter_s
        self.tau_body = rng.uniform(0.10, 0.20)
        self.tau_wing = rng.uniform(0.60, 0.72)
        self.tau_leg = rng.uniform(0.35, 0.5)
        self.leg_px = max(1, int(round(0.05 * fly_px / 2.5)))
        self.edge_light = rng.uniform(0.1, 0.25)
        self.edge_px = max(0.5, 0.035 * fly_px)
        if fly.kind == "unlike":  # its own appearance, from its own generator
            r = fly_rng if fly_rng is not None else np.random.default_rng(0)
            self.tau_wing = r.uniform(0.55, 0.78)
            self.tau_base = r.uniform(0.55, 0.85)
            self.tau_vein = r.uniform(0.30, 0.60)
            self.vein_px = max(1, int(round(0.012 * fly_px)))

    def appearance(self) -> dict:
        out = {"tau_body": self.tau_body, "tau_wing": self.tau_wing, "tau_leg": self.tau_leg}
        if self.fly.kind == "unlike":
            out.update(tau_wing_base=self.tau_base, tau_vein=self.tau_vein)
        return out

    def frame(self, k: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Images (uint8) and label masks of frame k in every camera."""
        t = k / self.fps
        poses = self.motion.poses(t + self.sub)  # (S, 15)
        mid = poses[len(poses) // 2]
        fly = self.fly
        opaque = fly.opaque_rings(mid)
        wings = {s: fly.wing_outlines(poses, s) for s in SIDES}  # (S, 1, n, 3)
        details = {s: fly.wing_details(poses, s) for s in SIDES}
        legs = fly.legs(mid, float(self.motion.leg_state(t))) if self.legs_on else None
        pts = [r.reshape(-1, 3) for r in opaque] + [w.reshape(-1, 3) for w in wings.values()]
        if legs is not None:
            pts.append(legs)
        allpts = np.concatenate(pts)
        images, labels = [], []
        for look in self.looks:
            img, lab = self._render(look, opaque, wings, details, legs, mid, allpts)
            images.append(img)
            labels.append(lab)
        return images, labels

    def _render(self, look: CameraLook, opaque, wings, details, legs, mid, allpts):
        cam = look.camera
        depth = float(cam.depth(mid[:3]))
        sigma = abs(depth - look.focus_depth) * look.defocus_per_mm if self.defocus else 0.0
        pad = int(3 * sigma) + 4
        box = bounding_box(cam.project(allpts), cam, pad=pad)
        x0, y0, x1, y1 = box
        h, w = y1 - y0, x1 - x0
        label = np.zeros((cam.height, cam.width), np.uint8)
        noise = np.empty((cam.height, cam.width), np.float32)
        cv2.randn(noise, 0.0, 1.0)  # 3x faster than numpy's normals; seeded by the caller
        noise *= look.noise_scale
        img = look.background + noise
        if h > 0 and w > 0 and np.all(cam.depth(allpts) > 0):
            lab = label[y0:y1, x0:x1]
            body = np.zeros((h, w), np.uint8)
            for rings in opaque:
                render_rings(rings, cam, body, box=box, supersample=_SS)
            # the cuticle is thinner towards the silhouette's edge: lighter there
            inside = cv2.distanceTransform((body >= 128).view(np.uint8), cv2.DIST_L2, 3)
            tau_b = self.tau_body + self.edge_light * np.exp(-inside / self.edge_px)
            t_roi = 1.0 - (1.0 - tau_b) * (body.astype(np.float32) / 255.0)
            roi = np.zeros((h, w), np.uint8)
            for side in SIDES:
                n_sub = len(wings[side])
                acc = np.zeros((h, w), np.float32)
                for j, r in enumerate(wings[side]):
                    roi[:] = 0
                    render_rings(r, cam, roi, box=box, closed_outline=True, supersample=_SS)
                    acc += roi
                    if j == n_sub // 2:
                        lab |= (roi >= 128).astype(np.uint8) * np.uint8(LABEL_BITS[side])
                t_roi *= 1.0 - ((1.0 - self.tau_wing) / (255.0 * n_sub)) * acc
                if details[side] is not None:
                    t_roi *= self._wing_details(cam, box, details[side], n_sub, roi)
            if legs is not None:
                leg_img = np.zeros((h, w), np.uint8)
                n_legs = 6
                px = np.round((cam.project(legs) - [x0, y0]) * 16).astype(np.int32)
                cv2.polylines(leg_img, list(px.reshape(n_legs, -1, 2)), False, 255, self.leg_px,
                              cv2.LINE_AA, 4)
                t_roi *= 1.0 - (1.0 - self.tau_leg) * (leg_img.astype(np.float32) / 255.0)
            else:
                leg_img = np.zeros((h, w), np.uint8)
            solid = body >= 128
            lab |= solid.astype(np.uint8) * np.uint8(LABEL_BITS["body"])
            lab |= ((leg_img >= 128) & ~solid).astype(np.uint8) * np.uint8(LABEL_BITS["legs"])
            if sigma > 0.3:
                t_roi = cv2.GaussianBlur(t_roi, (0, 0), sigma)
            bg = look.background[y0:y1, x0:x1]
            # shot noise: darker pixels are less noisy (scale by the square root of intensity)
            img[y0:y1, x0:x1] = bg * t_roi + noise[y0:y1, x0:x1] * np.sqrt(t_roi)
        return cv2.convertScaleAbs(img, alpha=255.0), label

    def _wing_details(self, cam: Camera, box, details, n_sub: int, roi) -> np.ndarray:
        """Transmission (h, w) of an unlike wing's darker base and veins, averaged over the
        shutter's sub-samples."""
        base, veins = details
        h, w = roi.shape
        acc_b = np.zeros((h, w), np.float32)
        acc_v = np.zeros((h, w), np.float32)
        line = np.zeros((h, w), np.uint8)
        for j in range(n_sub):
            roi[:] = 0
            render_rings(base[j], cam, roi, box=box, closed_outline=True)
            acc_b += roi
            line[:] = 0
            px = [np.round((cam.project(v[j]) - box[:2]) * 16).astype(np.int32) for v in veins]
            cv2.polylines(line, px, False, 255, self.vein_px, cv2.LINE_AA, 4)
            acc_v += line
        return ((1.0 - ((1.0 - self.tau_base) / (255.0 * n_sub)) * acc_b)
                * (1.0 - ((1.0 - self.tau_vein) / (255.0 * n_sub)) * acc_v))
