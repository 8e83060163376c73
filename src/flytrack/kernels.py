"""Compiled inner loops of registration and of the roll constraint (numba).

What the tracker does per model point, per search sample or per sigma point, tens of
thousands of times a frame, written as plain loops and compiled: in numpy these steps are
dozens of small array operations whose overhead, not their arithmetic, was the tracker's
time. Each function is the exact computation its caller documents; the tests hold them
to straightforward numpy references.

Compiled code is cached next to this file (``cache=True``), so only the first run on a
machine pays the compilation.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["gate", "occluding_points", "pluecker_rays", "roll_symmetry_step", "search_edges"]


@njit(cache=True)
def _spline_normal(pts, start, count, j, step):
    """Unit normal (right of travel) at pixel j of the closed contour pts[start:start+count]
    from the closed uniform cubic B-spline whose control points are every step-th pixel."""
    n = (count + step - 1) // step
    if n < 4:
        a = start + (j + 1) % count
        b = start + (j - 1 + count) % count
        dx = pts[a, 0] - pts[b, 0]
        dy = pts[a, 1] - pts[b, 1]
    else:
        t = j / step
        i = int(np.floor(t))
        u = t - i
        w0 = -(1.0 - u) ** 2 / 2.0
        w1 = (3.0 * u * u - 4.0 * u) / 2.0
        w2 = (-3.0 * u * u + 2.0 * u + 1.0) / 2.0
        w3 = u * u / 2.0
        dx = 0.0
        dy = 0.0
        for k, wk in ((-1, w0), (0, w1), (1, w2), (2, w3)):
            c = start + ((i + k) % n) * step
            dx += wk * pts[c, 0]
            dy += wk * pts[c, 1]
    nx, ny = dy, -dx
    norm = np.sqrt(nx * nx + ny * ny)
    if norm < 1e-12:
        norm = 1e-12
    return nx / norm, ny / norm


@njit(cache=True)
def occluding_points(pts, starts, signs, rel, w, h, step, on_px):
    """Model points on a silhouette's outer boundary and the boundary's outward normals.

    ``pts`` (K, 2) int: the pixels of the silhouette's outer contours, one after the other,
    contour c from ``starts[c]`` to ``starts[c + 1]``, whose outside lies on the side
    ``signs[c]`` (+1: right of travel); ``rel`` (N, 2): the projected model points in the
    same box of size ``w`` x ``h``. A point is on the boundary when a contour pixel lies
    within ``on_px + 0.5`` px of it; each contour pixel keeps its outermost point (largest
    offset along the outward normal), if that lies no more than ``on_px`` inside.

    Returns the kept points' indices, ordered along the contours, and their normals.
    """
    K = pts.shape[0]
    N = rel.shape[0]
    owner = np.full((h, w), -1, np.int64)  # the contour pixel at each box pixel (last wins)
    for k in range(K):
        x = min(max(pts[k, 0], 0), w - 1)
        y = min(max(pts[k, 1], 0), h - 1)
        owner[y, x] = k
    limit = (on_px + 0.5) ** 2
    best_out = np.full(K, -np.inf)
    best_pt = np.full(K, -1, np.int64)
    best_nx = np.zeros(K)
    best_ny = np.zeros(K)
    n_contours = starts.shape[0] - 1
    for p in range(N):
        cx = int(np.floor(rel[p, 0] + 0.5))
        cy = int(np.floor(rel[p, 1] + 0.5))
        d_best = np.inf
        k_best = -1
        for dy in range(-2, 3):
            y = cy + dy
            if y < 0 or y >= h:
                continue
            for dx in range(-2, 3):
                x = cx + dx
                if x < 0 or x >= w:
                    continue
                k = owner[y, x]
                if k < 0:
                    continue
                gx = rel[p, 0] - pts[k, 0]
                gy = rel[p, 1] - pts[k, 1]
                d = gx * gx + gy * gy
                if d < d_best:
                    d_best = d
                    k_best = k
        if k_best < 0 or d_best > limit:
            continue
        c = 0
        while c + 1 < n_contours and starts[c + 1] <= k_best:
            c += 1
        nx, ny = _spline_normal(pts, starts[c], starts[c + 1] - starts[c], k_best - starts[c],
                                step)
        nx *= signs[c]
        ny *= signs[c]
        out = (rel[p, 0] - pts[k_best, 0]) * nx + (rel[p, 1] - pts[k_best, 1]) * ny
        if out > best_out[k_best]:
            best_out[k_best] = out
            best_pt[k_best] = p
            best_nx[k_best] = nx
            best_ny[k_best] = ny
    m = 0
    for k in range(K):
        if best_pt[k] >= 0 and best_out[k] > -on_px:
            m += 1
    idx = np.empty(m, np.int64)
    normals = np.empty((m, 2))
    m = 0
    for k in range(K):
        if best_pt[k] >= 0 and best_out[k] > -on_px:
            idx[m] = best_pt[k]
            normals[m, 0] = best_nx[k]
            normals[m, 1] = best_ny[k]
            m += 1
    return idx, normals


@njit(cache=True)
def search_edges(image, origin, size, rel, normal, channel, search, step):
    """Signed distance along each normal to the nearest edge of its mask, or NaN.

    ``image`` (H, W, C) float32 atlas; point i lies at ``rel[i]`` in its own tile (origin
    ``origin[i]``, size ``size[i]``; outside the tile the mask is 0) and is searched in
    channel ``channel[i]``, at samples ``s = -search[i], -search[i] + step, ..`` up to
    ``+search[i]`` along ``normal[i]``, bilinearly interpolated. The edge is where the
    mask crosses 0.5 from inside to outside, linearly interpolated between samples; the
    crossing nearest to the start wins.
    """
    n = rel.shape[0]
    out = np.full(n, np.nan)
    for i in range(n):
        L = int(np.floor(2.0 * search[i] / step + 0.5)) + 1
        w = size[i, 0]
        h = size[i, 1]
        ch = channel[i]
        prev = 0.0
        best = np.inf
        for j in range(L):
            s = -search[i] + j * step
            x = rel[i, 0] + s * normal[i, 0]
            y = rel[i, 1] + s * normal[i, 1]
            v = 0.0
            if x > -1.0 and y > -1.0 and x < w and y < h:
                x0 = int(np.floor(x))
                y0 = int(np.floor(y))
                fx = x - x0
                fy = y - y0
                for yy, wy in ((y0, 1.0 - fy), (y0 + 1, fy)):
                    if yy < 0 or yy >= h or wy == 0.0:
                        continue
                    for xx, wx in ((x0, 1.0 - fx), (x0 + 1, fx)):
                        if xx < 0 or xx >= w or wx == 0.0:
                            continue
                        v += wy * wx * image[origin[i, 1] + yy, origin[i, 0] + xx, ch]
            if j > 0 and prev >= 0.5 and v < 0.5:
                frac = (prev - 0.5) / max(prev - v, 1e-6)
                where = s - step + frac * step
                if abs(where) < abs(best):
                    best = where
            prev = v
        if np.isfinite(best):
            out[i] = best
    return out


@njit(cache=True)
def _quat_matrix(q):
    """Rotation matrix of a unit scalar-last quaternion (Eq. 4)."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - z * w)
    R[0, 2] = 2 * (x * z + y * w)
    R[1, 0] = 2 * (x * y + z * w)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - x * w)
    R[2, 0] = 2 * (x * z - y * w)
    R[2, 1] = 2 * (y * z + x * w)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


@njit(cache=True)
def _top_eigenvector(N):
    """Unit eigenvector of the largest eigenvalue of a symmetric 4 x 4 matrix (cyclic
    Jacobi rotations)."""
    A = N.copy()
    V = np.eye(4)
    for _ in range(30):
        off = 0.0
        for p in range(3):
            for q in range(p + 1, 4):
                off += A[p, q] * A[p, q]
        if off < 1e-30:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                if abs(A[p, q]) < 1e-300:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * A[p, q])
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(4):  # A <- A J (columns p, q)
                    akp, akq = A[k, p], A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(4):  # A <- J^T A (rows p, q)
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                for k in range(4):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    best = 0
    for i in range(1, 4):
        if A[i, i] > A[best, best]:
            best = i
    v = V[:, best].copy()
    return v / np.sqrt(np.sum(v * v))


@njit(cache=True)
def _normalize_quats(x):
    for s in (3, 7, 11):
        n = np.sqrt(x[s] ** 2 + x[s + 1] ** 2 + x[s + 2] ** 2 + x[s + 3] ** 2)
        for k in range(4):
            x[s + k] /= n


@njit(cache=True)
def roll_symmetry_step(P, hinges, moments, sums, min_projection, max_roll):
    """One pass of the roll-symmetry projection w2 (Appendix, Eqs. A1-A6) of states
    (S, 15) with unit quaternions; see :func:`flytrack.constraints.roll_symmetry`.

    Per wing (0 left, 1 right): ``hinges[i]`` its hinge T_bw, ``moments[i]`` and
    ``sums[i]`` the moments C = sum X X^T and s = sum X of its outline points. The wing
    joint keeping the wing's points in place is Horn's quaternion of
    ``H = C A^T + s t^T`` (A = Rx^T Rw, t = Rx^T T_bw - T_bw). ``max_roll`` < 0: unbounded.
    """
    out = P.copy()
    for r in range(P.shape[0]):
        x = out[r]
        RwL = _quat_matrix(x[7:11])
        RwR = _quat_matrix(x[11:15])
        # A1-A3: the wings' angles in the transverse plane, the roll that makes them mirror
        aL = np.arctan2(RwL[2, 1], RwL[1, 1])
        aR = np.arctan2(-RwR[2, 1], -RwR[1, 1])
        strength = min(np.hypot(RwL[1, 1], RwL[2, 1]), np.hypot(RwR[1, 1], RwR[2, 1]))
        d = (aL + aR - np.pi) / 2.0
        rho = d - np.pi * np.floor((d + np.pi / 2.0) / np.pi)
        if strength < min_projection:
            rho = 0.0
        if max_roll >= 0.0:
            rho = min(max(rho, -max_roll), max_roll)
        # A4-A5: qb' = qb qx(rho)
        sx, cw = np.sin(rho / 2.0), np.cos(rho / 2.0)
        bx, by, bz, bw = x[3], x[4], x[5], x[6]
        x[3] = bw * sx + bx * cw
        x[4] = by * cw + bz * sx
        x[5] = bz * cw - by * sx
        x[6] = bw * cw - bx * sx
        c, s = np.cos(rho), np.sin(rho)
        RxT = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
        # A6, each wing
        for i in range(2):
            Rw = RwL if i == 0 else RwR
            A = RxT @ Rw
            h = hinges[i]
            t = RxT @ h - h
            H = moments[i] @ A.T
            for a in range(3):
                for b in range(3):
                    H[a, b] += sums[i, a] * t[b]
            N = np.empty((4, 4))
            N[0, 0] = H[0, 0] + H[1, 1] + H[2, 2]
            N[1, 1] = H[0, 0] - H[1, 1] - H[2, 2]
            N[2, 2] = -H[0, 0] + H[1, 1] - H[2, 2]
            N[3, 3] = -H[0, 0] - H[1, 1] + H[2, 2]
            N[0, 1] = N[1, 0] = H[1, 2] - H[2, 1]
            N[0, 2] = N[2, 0] = H[2, 0] - H[0, 2]
            N[0, 3] = N[3, 0] = H[0, 1] - H[1, 0]
            N[1, 2] = N[2, 1] = H[0, 1] + H[1, 0]
            N[1, 3] = N[3, 1] = H[2, 0] + H[0, 2]
            N[2, 3] = N[3, 2] = H[1, 2] + H[2, 1]
            v = _top_eigenvector(N)  # (w, x, y, z)
            o = 7 + 4 * i
            x[o], x[o + 1], x[o + 2], x[o + 3] = v[1], v[2], v[3], v[0]
        _normalize_quats(x)
        for o in (3, 7, 11):  # each quaternion on its input's side
            dot = 0.0
            for k in range(4):
                dot += x[o + k] * P[r, o + k]
            if dot < 0:
                for k in range(4):
                    x[o + k] = -x[o + k]
    return out


@njit(cache=True)
def gate(offset, keys, ok, n_keys, min_gate, k_mad):
    """Robust gate per group of equal ``keys``: of the candidates ``ok``, True where the
    offset lies within ``max(min_gate, k_mad * 1.4826 * MAD)`` of its group's median."""
    out = np.zeros(offset.shape[0], np.bool_)
    for g in range(n_keys):
        sel = np.flatnonzero(ok & (keys == g))
        if sel.size == 0:
            continue
        v = offset[sel]
        med = np.median(v)
        dev = np.abs(v - med)
        lim = max(min_gate, k_mad * 1.4826 * np.median(dev))
        for i in range(sel.size):
            if dev[i] <= lim:
                out[sel[i]] = True
    return out


@njit(cache=True)
def pluecker_rays(pixels, cam, back, centers):
    """Pluecker lines (n, m) of (undistorted) pixels (K, 2) seen by cameras ``cam``:
    ``n = normalize(back[c] [e; 1])`` with ``back[c] = R^T K^-1``, ``m = C_c x n`` (Eq. 13)."""
    k = pixels.shape[0]
    n = np.empty((k, 3))
    m = np.empty((k, 3))
    for i in range(k):
        B = back[cam[i]]
        C = centers[cam[i]]
        u, v = pixels[i, 0], pixels[i, 1]
        d0 = B[0, 0] * u + B[0, 1] * v + B[0, 2]
        d1 = B[1, 0] * u + B[1, 1] * v + B[1, 2]
        d2 = B[2, 0] * u + B[2, 1] * v + B[2, 2]
        s = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d0, d1, d2 = d0 / s, d1 / s, d2 / s
        n[i, 0], n[i, 1], n[i, 2] = d0, d1, d2
        m[i, 0] = C[1] * d2 - C[2] * d1
        m[i, 1] = C[2] * d0 - C[0] * d2
        m[i, 2] = C[0] * d1 - C[1] * d0
    return n, m
