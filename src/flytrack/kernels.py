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

__all__ = ["best_window", "fill_slabs", "gate", "occluding_points", "occluding_points_blocks",
           "pluecker_rays", "point_ray_residuals", "polygon_spans", "quat_matrices",
           "roll_symmetry_passes", "search_edges", "slab_hulls"]


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def _bilinear(image, ox, oy, w, h, ch, x, y):
    """The tile (origin ox, oy; size w x h) of channel ch at (x, y), bilinear, 0 outside."""
    if not (x > -1.0 and y > -1.0 and x < w and y < h):
        return 0.0
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    fx = x - x0
    fy = y - y0
    v = 0.0
    for yy, wy in ((y0, 1.0 - fy), (y0 + 1, fy)):
        if yy < 0 or yy >= h or wy == 0.0:
            continue
        for xx, wx in ((x0, 1.0 - fx), (x0 + 1, fx)):
            if xx < 0 or xx >= w or wx == 0.0:
                continue
            v += wy * wx * image[oy + yy, ox + xx, ch]
    return v


@njit(cache=True, nogil=True)
def search_edges(image, origin, size, rel, normal, channel, search, step):
    """Signed distance along each normal to the nearest edge of its mask, or NaN.

    ``image`` (H, W, C) float32 atlas; point i lies at ``rel[i]`` in its own tile (origin
    ``origin[i]``, size ``size[i]``; outside the tile the mask is 0) and is searched in
    channel ``channel[i]``, at samples ``s = -search[i], -search[i] + step, ..`` up to
    ``+search[i]`` along ``normal[i]``, bilinearly interpolated. The edge is where the
    mask crosses 0.5 from inside to outside, linearly interpolated between samples; the
    crossing nearest to the start wins (the first along the normal, of two as near).

    The intervals between samples are visited outwards from the start, nearest first, and
    the search ends when no interval left can hold a nearer crossing: the profile is
    sampled only as far as the edge.
    """
    n = rel.shape[0]
    out = np.full(n, np.nan)
    prof = np.empty(4096)
    for i in range(n):
        L = int(np.floor(2.0 * search[i] / step + 0.5)) + 1
        if L < 2 or L > prof.shape[0]:
            continue
        w, h, ch = size[i, 0], size[i, 1], channel[i]
        ox, oy = origin[i, 0], origin[i, 1]
        px, py, nx, ny = rel[i, 0], rel[i, 1], normal[i, 0], normal[i, 1]
        s0 = -search[i]
        # the interval (between samples j-1 and j) that holds s = 0, or the nearest one
        jc = int(np.floor((0.0 - s0) / step)) + 1
        jc = min(max(jc, 1), L - 1)
        lo, hi = jc - 1, jc  # the samples computed so far: lo .. hi
        prof[lo] = _bilinear(image, ox, oy, w, h, ch, px + (s0 + lo * step) * nx,
                             py + (s0 + lo * step) * ny)
        prof[hi] = _bilinear(image, ox, oy, w, h, ch, px + (s0 + hi * step) * nx,
                             py + (s0 + hi * step) * ny)
        left, right = jc - 1, jc + 1  # the next intervals to visit on either side
        j = jc
        best = np.inf
        best_j = L
        while True:
            a, b = prof[j - 1], prof[j]
            if a >= 0.5 and b < 0.5:
                where = s0 + (j - 1) * step + (a - 0.5) / max(a - b, 1e-6) * step
                if abs(where) < best or (abs(where) == best and j < best_j):
                    best = abs(where)
                    best_j = j
                    out[i] = where
            # the nearer of the next intervals, by the distance of its near end to 0
            dl = abs(s0 + left * step) if left >= 1 else np.inf
            dr = abs(s0 + (right - 1) * step) if right <= L - 1 else np.inf
            if min(dl, dr) > best or (dl == np.inf and dr == np.inf):
                break
            if dl <= dr:
                j = left
                left -= 1
                lo = j - 1
                s = s0 + lo * step
                prof[lo] = _bilinear(image, ox, oy, w, h, ch, px + s * nx, py + s * ny)
            else:
                j = right
                right += 1
                hi = j
                s = s0 + hi * step
                prof[hi] = _bilinear(image, ox, oy, w, h, ch, px + s * nx, py + s * ny)
    return out


@njit(cache=True, nogil=True)
def _quat_matrix_to(q, R):
    """R (3, 3) set to the rotation matrix of a unit scalar-last quaternion (Eq. 4)."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - z * w)
    R[0, 2] = 2 * (x * z + y * w)
    R[1, 0] = 2 * (x * y + z * w)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - x * w)
    R[2, 0] = 2 * (x * z - y * w)
    R[2, 1] = 2 * (y * z + x * w)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True, nogil=True)
def _quat_matrix(q):
    """Rotation matrix of a unit scalar-last quaternion (Eq. 4)."""
    R = np.empty((3, 3))
    _quat_matrix_to(q, R)
    return R


@njit(cache=True, nogil=True)
def _top_eigenvector_to(N, A, V, v):
    """v (4,) set to the unit eigenvector of the largest eigenvalue of a symmetric 4 x 4
    matrix N (cyclic Jacobi rotations; A and V: 4 x 4 work arrays)."""
    A[:] = N
    V[:] = 0.0
    for i in range(4):
        V[i, i] = 1.0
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
    size = 0.0
    for k in range(4):
        size += V[k, best] * V[k, best]
    size = np.sqrt(size)
    for k in range(4):
        v[k] = V[k, best] / size


@njit(cache=True, nogil=True)
def _normalize_quats(x):
    for s in (3, 7, 11):
        n = np.sqrt(x[s] ** 2 + x[s + 1] ** 2 + x[s + 2] ** 2 + x[s + 3] ** 2)
        for k in range(4):
            x[s + k] /= n


@njit(cache=True, nogil=True)
def roll_symmetry_passes(P, hinges, moments, sums, min_projection, max_roll, passes=1,
                         normalize=0):
    """``passes`` passes of the roll-symmetry projection w2 (Appendix, Eqs. A1-A6) of
    states (S, 15), each state's quaternions first put to unit length ``normalize`` times
    (w1; each time as numpy's ``q / |q|``, so that the result is that of the steps done
    one after the other); see :func:`flytrack.constraints.roll_symmetry`.

    Per wing (0 left, 1 right): ``hinges[i]`` its hinge T_bw, ``moments[i]`` and
    ``sums[i]`` the moments C = sum X X^T and s = sum X of its outline points. The wing
    joint keeping the wing's points in place is Horn's quaternion of
    ``H = C A^T + s t^T`` (A = Rx^T Rw, t = Rx^T T_bw - T_bw). ``max_roll`` < 0: unbounded.
    """
    out = P.copy()
    before = np.empty(P.shape[1])
    RwL, RwR, RxT = np.empty((3, 3)), np.empty((3, 3)), np.zeros((3, 3))
    RxT[0, 0] = 1.0
    N, work_a, work_v, v = np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4)), np.empty(4)
    for r in range(P.shape[0]):
        x = out[r]
        for _ in range(normalize):
            _normalize_quats(x)
        for _ in range(passes):
            before[:] = x
            _quat_matrix_to(x[7:11], RwL)
            _quat_matrix_to(x[11:15], RwR)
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
            RxT[1, 1], RxT[1, 2], RxT[2, 1], RxT[2, 2] = c, s, -s, c
            # A6, each wing
            for i in range(2):
                A = RxT @ (RwL if i == 0 else RwR)
                h = hinges[i]
                t = RxT @ h - h
                H = moments[i] @ A.T
                for a in range(3):
                    for b in range(3):
                        H[a, b] += sums[i, a] * t[b]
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
                _top_eigenvector_to(N, work_a, work_v, v)  # (w, x, y, z)
                o = 7 + 4 * i
                x[o], x[o + 1], x[o + 2], x[o + 3] = v[1], v[2], v[3], v[0]
            _normalize_quats(x)
            for o in (3, 7, 11):  # each quaternion on its pass's input's side
                dot = 0.0
                for k in range(4):
                    dot += x[o + k] * before[o + k]
                if dot < 0:
                    for k in range(4):
                        x[o + k] = -x[o + k]
    return out


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def slab_hulls(rings):
    """Convex hulls of consecutive ring pairs of a tube's projected rings (n_u, n_v, 2)
    (integer pixels), by Andrew's monotone chain: their points one hull after the other
    and where each starts (n_u - 1 + 1 offsets), each hull in order around it."""
    n_u, n_v = rings.shape[0], rings.shape[1]
    out = np.empty(((n_u - 1) * (2 * n_v + 1), 2), rings.dtype)
    starts = np.zeros(n_u, np.int64)
    pos = 0
    pts = np.empty((2 * n_v, 2), rings.dtype)
    hull = np.empty((4 * n_v + 1, 2), rings.dtype)
    key = np.empty(2 * n_v, np.int64)
    order = np.empty(2 * n_v, np.int64)
    for i in range(n_u - 1):
        pts[:n_v] = rings[i]
        pts[n_v:] = rings[i + 1]
        for j in range(2 * n_v):  # by x, then y (insertion sort: a few dozen points)
            key[j] = (np.int64(pts[j, 0]) + (1 << 30)) * (1 << 32) + np.int64(pts[j, 1]) + (1 << 30)
            order[j] = j
            t = j
            while t > 0 and key[order[t - 1]] > key[j]:
                order[t] = order[t - 1]
                t -= 1
            order[t] = j
        k = 0
        for sweep in range(2):  # lower hull, then upper hull
            base = k
            for jj in range(2 * n_v):
                j = order[jj] if sweep == 0 else order[2 * n_v - 1 - jj]
                while k >= base + 2:
                    ax = hull[k - 1, 0] - hull[k - 2, 0]
                    ay = hull[k - 1, 1] - hull[k - 2, 1]
                    bx = pts[j, 0] - hull[k - 2, 0]
                    by = pts[j, 1] - hull[k - 2, 1]
                    if ax * by - ay * bx > 0:
                        break
                    k -= 1
                hull[k] = pts[j]
                k += 1
            k -= 1  # the last point of each half starts the other
        if k < 1:
            k = 1
        out[pos:pos + k] = hull[:k]
        pos += k
        starts[i + 1] = pos
    return out[:pos], starts


#: OpenCV's drawing works in fixed point with this many fractional bits
_XY_SHIFT = 16
_XY_ONE = 1 << _XY_SHIFT


@njit(cache=True, nogil=True, inline="always")
def _c_div(a, b):
    """Integer division truncated toward zero, as C's."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b > 0) else -q


@njit(cache=True, nogil=True)
def _clip_line(w, h, x1, y1, x2, y2):
    """OpenCV's clipLine: the segment clipped to the box [0, w-1] x [0, h-1] (int64), and
    whether any of it is inside."""
    if w <= 0 or h <= 0:
        return False, x1, y1, x2, y2
    right, bottom = w - 1, h - 1
    c1 = (x1 < 0) + (x1 > right) * 2 + (y1 < 0) * 4 + (y1 > bottom) * 8
    c2 = (x2 < 0) + (x2 > right) * 2 + (y2 < 0) * 4 + (y2 > bottom) * 8
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            a = 0 if c1 < 8 else bottom
            x1 += np.int64(float(a - y1) * (x2 - x1) / (y2 - y1))
            y1 = a
            c1 = (x1 < 0) + (x1 > right) * 2
        if c2 & 12:
            a = 0 if c2 < 8 else bottom
            x2 += np.int64(float(a - y2) * (x2 - x1) / (y2 - y1))
            y2 = a
            c2 = (x2 < 0) + (x2 > right) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                a = 0 if c1 == 1 else right
                y1 += np.int64(float(a - x1) * (y2 - y1) / (x2 - x1))
                x1 = a
                c1 = 0
            if c2:
                a = 0 if c2 == 1 else right
                y2 += np.int64(float(a - x2) * (y2 - y1) / (x2 - x1))
                x2 = a
                c2 = 0
    return (c1 | c2) == 0, x1, y1, x2, y2


@njit(cache=True, nogil=True, inline="always")
def _put(img, x, y):
    if 0 <= x < img.shape[1] and 0 <= y < img.shape[0]:
        img[y, x] = 255


@njit(cache=True, nogil=True)
def _line_fixed(img, x1, y1, x2, y2):
    """OpenCV's 8-connected line between two points of ``_XY_SHIFT`` fractional bits."""
    inside, x1, y1, x2, y2 = _clip_line(np.int64(img.shape[1]) << _XY_SHIFT,
                                        np.int64(img.shape[0]) << _XY_SHIFT, x1, y1, x2, y2)
    if not inside:
        return
    dx, dy = x2 - x1, y2 - y1
    if abs(dx) > abs(dy):
        if dx < 0:
            x1, x2, y1, y2, dy = x2, x1, y2, y1, -dy
        ax = abs(dx)
        y_step = _c_div(dy << _XY_SHIFT, ax | 1)
        count = (x2 - x1) >> _XY_SHIFT
    else:
        if dy < 0:
            x1, x2, y1, y2, dx = x2, x1, y2, y1, -dx
        x_step = _c_div(dx << _XY_SHIFT, abs(dy) | 1)
        count = (y2 - y1) >> _XY_SHIFT
    half = _XY_ONE >> 1
    x1 += half
    y1 += half
    _put(img, (x2 + half) >> _XY_SHIFT, (y2 + half) >> _XY_SHIFT)
    if abs(dx) > abs(dy):
        x = x1 >> _XY_SHIFT
        while count >= 0:
            _put(img, x, y1 >> _XY_SHIFT)
            x += 1
            y1 += y_step
            count -= 1
    else:
        y = y1 >> _XY_SHIFT
        while count >= 0:
            _put(img, x1 >> _XY_SHIFT, y)
            x1 += x_step
            y += 1
            count -= 1


@njit(cache=True, nogil=True)
def _fill_convex(img, v, shift, work):
    """``cv2.fillConvexPoly(img, v, 255, cv2.LINE_8, shift)`` of the polygon v (n, 2),
    pixel for pixel: its outline drawn as OpenCV's fixed-point lines, then its scan lines
    filled between its left and right edges as OpenCV steps them. ``work``: (5, 2) int64
    scratch."""
    npts = v.shape[0]
    if npts == 0:
        return
    h, w = img.shape[0], img.shape[1]
    up = _XY_SHIFT - shift
    delta = (1 << shift) >> 1
    half = _XY_ONE >> 1
    px0, py0 = np.int64(v[npts - 1, 0]) << up, np.int64(v[npts - 1, 1]) << up
    xmin = xmax = np.int64(v[0, 0])
    ymin = ymax = np.int64(v[0, 1])
    imin = 0
    for i in range(npts):
        x, y = np.int64(v[i, 0]), np.int64(v[i, 1])
        if y < ymin:
            ymin = y
            imin = i
        ymax = max(ymax, y)
        xmax = max(xmax, x)
        xmin = min(xmin, x)
        px, py = x << up, y << up
        _line_fixed(img, px0, py0, px, py)
        px0, py0 = px, py
    xmin = (xmin + delta) >> shift
    xmax = (xmax + delta) >> shift
    ymin = (ymin + delta) >> shift
    ymax = (ymax + delta) >> shift
    if npts < 3 or xmax < 0 or ymax < 0 or xmin >= w or ymin >= h:
        return
    ymax = min(ymax, h - 1)
    # the two edges' vertex, step through the vertices, x and its step per scan line
    # (fixed point) and the scan line where they end
    e_idx, e_di, e_x, e_dx, e_ye = work[0], work[1], work[2], work[3], work[4]
    e_idx[:] = imin
    e_di[0], e_di[1] = 1, npts - 1
    e_x[:] = -_XY_ONE
    e_dx[:] = 0
    e_ye[:] = ymin
    edges = npts
    y = ymin
    while True:
        for i in range(2):
            if y >= e_ye[i]:
                idx0 = e_idx[i]
                di = e_di[i]
                idx = idx0 + di
                if idx >= npts:
                    idx -= npts
                while True:
                    more = edges > 0
                    edges -= 1
                    if not more:
                        break
                    ty = (np.int64(v[idx, 1]) + delta) >> shift
                    if ty > y:
                        xs = np.int64(v[idx0, 0]) << up
                        xe = np.int64(v[idx, 0]) << up
                        e_ye[i] = ty
                        e_dx[i] = _c_div((xe - xs) * 2 + (ty - y), 2 * (ty - y))
                        e_x[i] = xs
                        e_idx[i] = idx
                        break
                    idx0 = idx
                    idx += di
                    if idx >= npts:
                        idx -= npts
        if edges < 0:
            break
        if y >= 0:
            left, right = (1, 0) if e_x[0] > e_x[1] else (0, 1)
            x1 = (e_x[left] + half) >> _XY_SHIFT
            x2 = (e_x[right] + half) >> _XY_SHIFT
            if x2 >= 0 and x1 < w:
                img[y, max(x1, 0):min(x2, w - 1) + 1] = 255
        e_x[0] += e_dx[0]
        e_x[1] += e_dx[1]
        y += 1
        if y > ymax:
            break


@njit(cache=True, nogil=True)
def fill_slabs(img, rings, shift):
    """Each slab of a tube's projected rings (n_u, n_v, 2), fixed point with ``shift``
    fractional bits, filled into img (uint8) as ``cv2.fillConvexPoly`` (LINE_8) fills the
    slab's convex hull (:func:`slab_hulls`): the same pixels, in one call for the tube."""
    hulls, starts = slab_hulls(rings)
    work = np.empty((5, 2), np.int64)
    for k in range(starts.shape[0] - 1):
        _fill_convex(img, hulls[starts[k]:starts[k + 1]], shift, work)


@njit(cache=True, nogil=True)
def point_ray_residuals(poses, group, local, n, m, hinge_left, hinge_right):
    """Point-to-ray residuals ``X x n - m`` (S, M, 3) of M correspondences at S poses
    (Eq. 14): X is model point ``local[j]`` of part ``group[j]`` (0 body, 1 left wing,
    2 right wing) through the kinematic chain of Eqs. 5-6, ``X = T + Rb (Rw x + T_bw)``."""
    S = poses.shape[0]
    M = group.shape[0]
    out = np.empty((S, M, 3))
    for s in range(S):
        p = poses[s]
        Rb = _quat_matrix(p[3:7] / np.sqrt(np.sum(p[3:7] ** 2)))
        Rl = _quat_matrix(p[7:11] / np.sqrt(np.sum(p[7:11] ** 2)))
        Rr = _quat_matrix(p[11:15] / np.sqrt(np.sum(p[11:15] ** 2)))
        for j in range(M):
            x0, x1, x2 = local[j, 0], local[j, 1], local[j, 2]
            g = group[j]
            if g != 0:
                Rw = Rl if g == 1 else Rr
                h = hinge_left if g == 1 else hinge_right
                y0 = Rw[0, 0] * x0 + Rw[0, 1] * x1 + Rw[0, 2] * x2 + h[0]
                y1 = Rw[1, 0] * x0 + Rw[1, 1] * x1 + Rw[1, 2] * x2 + h[1]
                y2 = Rw[2, 0] * x0 + Rw[2, 1] * x1 + Rw[2, 2] * x2 + h[2]
                x0, x1, x2 = y0, y1, y2
            X0 = Rb[0, 0] * x0 + Rb[0, 1] * x1 + Rb[0, 2] * x2 + p[0]
            X1 = Rb[1, 0] * x0 + Rb[1, 1] * x1 + Rb[1, 2] * x2 + p[1]
            X2 = Rb[2, 0] * x0 + Rb[2, 1] * x1 + Rb[2, 2] * x2 + p[2]
            out[s, j, 0] = X1 * n[j, 2] - X2 * n[j, 1] - m[j, 0]
            out[s, j, 1] = X2 * n[j, 0] - X0 * n[j, 2] - m[j, 1]
            out[s, j, 2] = X0 * n[j, 1] - X1 * n[j, 0] - m[j, 2]
    return out


@njit(cache=True, nogil=True)
def best_window(feat_left, feat_right, hist_left, hist_right, rows, valid, chord_of_quaternions):
    """Eq. 8's search: the window of m consecutive database rows (among ``rows``) that best
    matches the last m tracked wing states, and its summed distance.

    Row features and history features are unit vectors (quaternions, or span directions);
    the distance of one sample is, per wing, the chord ``sqrt(2 - 2 |a.b|)`` of the
    quaternions up to sign or half the chord ``sqrt(2 - 2 a.b)`` of the spans. The window
    ending at row position j holds positions j-m+1 .. j; it counts when ``valid`` at its
    last row. Returns (position of the best window's last row in ``rows``, its cost), or
    (-1, inf).
    """
    m = hist_left.shape[0]
    k = hist_left.shape[1]
    best = np.inf
    best_j = -1
    for j in range(m - 1, rows.shape[0]):
        if not valid[rows[j]]:
            continue
        cost = 0.0
        for i in range(m):
            r = rows[j - m + 1 + i]
            for feats, hist in ((feat_left, hist_left), (feat_right, hist_right)):
                dot = 0.0
                for c in range(k):
                    dot += feats[r, c] * hist[i, c]
                if chord_of_quaternions:
                    cost += np.sqrt(max(2.0 - 2.0 * abs(dot), 0.0))
                else:
                    cost += 0.5 * np.sqrt(max(2.0 - 2.0 * dot, 0.0))
            if cost >= best:
                break
        if cost < best:
            best = cost
            best_j = j
    return best_j, best


@njit(cache=True, nogil=True)
def occluding_points_blocks(pts, starts, signs, contour_block, point_start, point_count, boxes,
                            rel, step, on_px, max_points):
    """:func:`occluding_points` for many silhouettes at once (one per camera and part).

    Block b: model points ``rel[point_start[b]:point_start[b] + point_count[b]]`` (pixels
    in its box, ``boxes[b] = (w, h)``); its contours are those c with
    ``contour_block[c] == b`` (contiguous, in order). Each block keeps at most
    ``max_points`` of its points, evenly spread along its contours. Returns the kept
    points' indices into ``rel``, their normals and their blocks.
    """
    n_blocks = point_start.shape[0]
    idx_out = np.empty(rel.shape[0], np.int64)
    nrm_out = np.empty((rel.shape[0], 2))
    blk_out = np.empty(rel.shape[0], np.int64)
    m = 0
    c0 = 0
    n_contours = contour_block.shape[0]
    for b in range(n_blocks):
        c1 = c0
        while c1 < n_contours and contour_block[c1] == b:
            c1 += 1
        if c1 == c0:
            continue
        a, z = starts[c0], starts[c1]
        local_starts = starts[c0:c1 + 1] - a
        p0 = point_start[b]
        idx, nrm = occluding_points(pts[a:z], local_starts, signs[c0:c1],
                                    rel[p0:p0 + point_count[b]], boxes[b, 0], boxes[b, 1],
                                    step, on_px)
        k = idx.shape[0]
        if k > max_points:
            pick = np.round(np.linspace(0.0, k - 1.0, max_points)).astype(np.int64)
        else:
            pick = np.arange(k)
        for j in range(pick.shape[0]):
            idx_out[m] = p0 + idx[pick[j]]
            nrm_out[m, 0] = nrm[pick[j], 0]
            nrm_out[m, 1] = nrm[pick[j], 1]
            blk_out[m] = b
            m += 1
        c0 = c1
    return idx_out[:m], nrm_out[:m], blk_out[:m]


@njit(cache=True, nogil=True)
def quat_matrices(q):
    """Rotation matrices (N, 3, 3) of scalar-last quaternions (N, 4), normalised first,
    and False if one of them has no direction (zero or not finite)."""
    n = q.shape[0]
    out = np.empty((n, 3, 3))
    for i in range(n):
        s = np.sqrt(q[i, 0] ** 2 + q[i, 1] ** 2 + q[i, 2] ** 2 + q[i, 3] ** 2)
        if not (s > 0.0 and s < np.inf):
            return out, False
        out[i] = _quat_matrix(q[i] / s)
    return out, True


@njit(cache=True, nogil=True)
def polygon_spans(poly, h, w):
    """The pixels of H closed polygons (H, n, 2) (x, y in pixels, the pixel centre at
    integers) whose centres are inside (even-odd rule) in an h x w image, as row spans:
    ``starts`` (H + 1,) and int32 rows ``(S, 3)`` of (row, first column, end column), those
    of polygon k at ``starts[k]:starts[k + 1]``. A polygon with a non-finite vertex has
    none. What wing placement scores thousands of hypotheses with: summing an image over
    a span is two lookups in its row-wise cumulative sum."""
    H, n = poly.shape[0], poly.shape[1]
    cap = max(16, H * 32)
    spans = np.empty((cap, 3), np.int32)
    starts = np.zeros(H + 1, np.int64)
    xs = np.empty(n)
    s = 0
    for k in range(H):
        starts[k] = s
        ymin, ymax, finite = np.inf, -np.inf, True
        for e in range(n):
            y = poly[k, e, 1]
            if not (np.isfinite(y) and np.isfinite(poly[k, e, 0])):
                finite = False
                break
            ymin = min(ymin, y)
            ymax = max(ymax, y)
        if not finite:
            continue
        r0 = max(0, int(np.ceil(ymin)))
        r1 = min(h - 1, int(np.floor(ymax)))
        for r in range(r0, r1 + 1):
            m = 0
            for e in range(n):
                x0, y0 = poly[k, e, 0], poly[k, e, 1]
                x1, y1 = poly[k, (e + 1) % n, 0], poly[k, (e + 1) % n, 1]
                if (y0 <= r < y1) or (y1 <= r < y0):
                    xs[m] = x0 + (r - y0) * (x1 - x0) / (y1 - y0)
                    m += 1
            for i in range(1, m):  # insertion sort: a handful of crossings
                v = xs[i]
                j = i - 1
                while j >= 0 and xs[j] > v:
                    xs[j + 1] = xs[j]
                    j -= 1
                xs[j + 1] = v
            for p in range(0, m - 1, 2):
                c0 = max(0, int(np.ceil(xs[p])))
                c1 = min(w - 1, int(np.floor(xs[p + 1])))
                if c1 < c0:
                    continue
                if s == spans.shape[0]:
                    grown = np.empty((2 * s, 3), np.int32)
                    grown[:s] = spans
                    spans = grown
                spans[s, 0] = r
                spans[s, 1] = c0
                spans[s, 2] = c1 + 1
                s += 1
    starts[H] = s
    return starts, spans[:s].copy()
