"""The sigma-point Kalman filter of the tracker, with constraint projection.

State ``p`` (15,) as DESIGN.md; prediction from the motion prior (Eq. 1); measurement
update by iterated registration (Eq. 2, Eqs. 13-14). The measurement model is the paper's:
``h(p) = M(p) X x n`` with ``z = m`` for every correspondence (3D model point X, Pluecker
ray (n, m)), so the innovation ``z - h(p)`` is minus the point-to-ray residual.

The sigma-point step is the central-difference form of the SPKF (Noergaard et al. 2000;
van der Merwe & Wan 2003): with ``P = S S^T`` (Cholesky) and 2n sigma points
``chi_j = x +- c S_j`` projected onto the constraints (``w = w2(w1(.))``, Julier & LaViola
2007), the statistically linearised measurement Jacobian is ``H S = D`` with
``D_j = (h(chi_j+) - h(chi_j-)) / 2c``. The measurement has hundreds to thousands of rows
and a diagonal noise R, so the update is written in information form (Woodbury), whose only
solves are n x n:

    A    = I + D^T R^-1 D                                  (n x n)
    x+   = x- + S A^-1 D^T R^-1 (z - h(x_i) - D S^-1 (x- - x_i))   (iterated, IEKF form)
    P+   = S A^-1 S^T

The update is iterated (Sibley et al. 2006) with the correspondences recomputed at each
iterate, like ICP (the paper). Residuals are weighted robustly (Huber) against edges of
clutter or of the other wing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .constraints import project
from .model import FlyModel, align_state
from .register import Correspondences, residuals, world_points

__all__ = ["FilterConfig", "UpdateResult", "mean_residual_px", "process_noise", "update"]


@dataclass(frozen=True)
class FilterConfig:
    """Noise and iteration options of the SPKF.

    Process noise is given as the largest plausible accelerations (the prediction error of
    a constant-velocity model over one frame is about ``a dt^2 / 2``), so that it follows
    the frame rate: translational ``accel_mm_s2``, body angular ``body_accel_rad_s2`` and
    wing angular ``wing_accel_rad_s2``.
    """

    accel_mm_s2: float = 2.0e5
    body_accel_rad_s2: float = 4.0e4
    wing_accel_rad_s2: float = 1.0e7
    min_sigma_mm: float = 0.004
    min_sigma_body_rad: float = 0.004
    min_sigma_wing_rad: float = 0.02
    pixel_sigma: float = 1.0
    huber_k: float = 2.0
    iterations: int = 5
    full_every: int = 3
    tol_px: float = 0.15
    spread: float = float(np.sqrt(3.0))
    roll_constraint: bool = True
    # whether the wings' edges may move the body's pose (the paper: yes, one joint fit);
    # False keeps a lost wing from dragging the body with it
    wings_inform_body: bool = True
    max_roll_step_deg: float | None = 2.0  # per projection; None: the paper's hard constraint
    # the symmetry fixes roll only while both wings stand out of the body's axis (their
    # span's projection on the transverse plane at least this): a wing error e turns into
    # a roll error of about e / projection. 0.7 helped some recordings and hurt escapes;
    # the bound on each roll step above is what keeps the body from turning over
    roll_min_projection: float = 0.2
    min_correspondences: int = 20


def process_noise(cfg: FilterConfig, dt: float) -> np.ndarray:
    """Diagonal process noise Q (15, 15) for a frame interval dt (s)."""
    sig_t = max(0.5 * cfg.accel_mm_s2 * dt * dt, cfg.min_sigma_mm)
    # a rotation by angle a moves the quaternion's components by about a / 2
    sig_b = max(0.5 * cfg.body_accel_rad_s2 * dt * dt, cfg.min_sigma_body_rad) / 2
    sig_w = max(0.5 * cfg.wing_accel_rad_s2 * dt * dt, cfg.min_sigma_wing_rad) / 2
    d = np.r_[np.full(3, sig_t), np.full(4, sig_b), np.full(8, sig_w)]
    return np.diag(d * d)


@dataclass
class UpdateResult:
    """The posterior of one frame and how it was reached."""

    x: np.ndarray
    P: np.ndarray
    corr: Correspondences
    residual_px: float
    iterations: int
    converged: bool
    history: list = field(default_factory=list)


def _landmark_points(model: FlyModel) -> tuple[np.ndarray, np.ndarray]:
    """(group, local point) of head, tail and both wing tips, for convergence checks."""
    sh = model.shape
    group = np.array([0, 0, 1, 2])
    local = np.stack([sh.head_tip, sh.tail, sh.wing_tip("left_wing"), sh.wing_tip("right_wing")])
    return group, local


def _project(p, model: FlyModel, cfg: FilterConfig):
    mr = None if cfg.max_roll_step_deg is None else np.deg2rad(cfg.max_roll_step_deg)
    return project(p, model, roll=cfg.roll_constraint, max_roll=mr,
                   min_projection=cfg.roll_min_projection)


def _sigma_residuals(model: FlyModel, x: np.ndarray, S: np.ndarray, corr: Correspondences,
                     c: float, cfg: FilterConfig):
    n = len(x)
    chi = np.concatenate([x + c * S.T, x - c * S.T])  # (2n, 15): rows are sigma points
    chi = _project(chi, model, cfg)
    y = residuals(model, chi, corr).reshape(2 * n, -1)  # (2n, 3M)
    D = (y[:n] - y[n:]).T / (2.0 * c)  # (3M, n)
    return D


def mean_residual_px(model: FlyModel, x: np.ndarray, corr: Correspondences) -> float:
    """Mean point-to-ray residual (px) of state x against its correspondences (NaN with
    none): what a fit reports."""
    if not len(corr):
        return float("nan")
    r = np.linalg.norm(residuals(model, x[None], corr)[0], axis=1) / corr.mm_per_px
    return float(np.mean(r))


def missed_edges_cost(residual_px, count, miss_px: float) -> np.ndarray:
    """How badly each of several fits fits its edges: its mean residual ``residual_px``
    (px) over ``count`` edges, taken over the most edges any of them matched, an edge it
    did not match counting ``miss_px`` (a fit that lost its edges has a small mean residual
    over the few it kept). NaN for all where none has an edge."""
    r, n = np.asarray(residual_px, float), np.asarray(count, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (np.where(n > 0, r, 0.0) * n + (n.max() - n) * miss_px) / n.max()


def update(model: FlyModel, x_pred: np.ndarray, P_pred: np.ndarray,
           correspond: Callable[[np.ndarray], Correspondences], cfg: FilterConfig | None = None,
           refine: Callable[[np.ndarray, Correspondences], Correspondences] | None = None,
           x_start: np.ndarray | None = None) -> UpdateResult:
    """Iterated SPKF measurement update of a predicted state.

    ``correspond(x)`` registers the model at state x and returns its correspondences;
    ``refine(x, corr)``, when given, searches the edges of the same model points again
    from x (cheap) and is used between full registrations (every ``full_every``-th
    iteration is a full one). ``x_start`` is the first iterate (default: the prediction),
    for continuing an update.
    """
    cfg = cfg or FilterConfig()
    x_pred = _project(x_pred, model, cfg)
    S = np.linalg.cholesky(P_pred + 1e-15 * np.eye(len(x_pred)))
    x = x_pred.copy() if x_start is None else align_state(
        _project(x_start, model, cfg), x_pred)
    A = np.eye(len(x))
    corr = Correspondences.empty()
    hist = []
    converged = False
    it = 0
    for it in range(1, cfg.iterations + 1):  # noqa: B007 (it is reported)
        if refine is None or (it - 1) % cfg.full_every == 0 or not len(corr):
            corr = correspond(x)
        else:
            corr = refine(x, corr)
        if len(corr) < cfg.min_correspondences:
            break
        r0 = residuals(model, x[None], corr)[0]  # (M, 3), mm
        sigma = cfg.pixel_sigma * corr.mm_per_px  # (M,)
        norm = np.linalg.norm(r0, axis=1) / sigma
        w = np.where(norm > cfg.huber_k, cfg.huber_k / np.maximum(norm, 1e-12), 1.0)
        rinv = np.repeat(w / (sigma * sigma), 3)  # diagonal of R^-1, (3M,)
        D = _sigma_residuals(model, x, S, corr, cfg.spread, cfg)
        if not cfg.wings_inform_body:
            # D = H S with S lower triangular: its first 7 columns are the body's
            # directions; the wing rows' dependence on them is removed
            D[np.repeat(corr.group != 0, 3), :7] = 0.0
        DtR = D.T * rinv  # (n, 3M)
        A = np.eye(len(x)) + DtR @ D
        delta = scipy.linalg.solve_triangular(S, x_pred - x, lower=True)
        innov = -r0.ravel() - D @ delta  # z - h(x_i) - H (x- - x_i)
        step = scipy.linalg.solve(A, DtR @ innov, assume_a="pos")
        x_new = _project(x_pred + S @ step, model, cfg)
        # converged when no landmark (head, tail, hinges, tips) moves by tol_px pixels
        lm = world_points(model, np.stack([x, x_new]), *_landmark_points(model))
        change = float(np.linalg.norm(lm[1] - lm[0], axis=1).max()
                       / np.median(corr.mm_per_px))
        x = x_new
        hist.append((len(corr), float(np.median(np.abs(corr.offset_px))), change))
        if change < cfg.tol_px:
            converged = True
            break
    P = S @ scipy.linalg.solve(A, S.T, assume_a="pos")
    P = 0.5 * (P + P.T)
    return UpdateResult(x, P, corr, mean_residual_px(model, x, corr), it, converged, hist)
