"""Foreground segmentation: background subtraction and the per-frame body/appendage mixture.

As the paper's "Foreground segmentation" (Fig. 2): the fly is found by background
subtraction, then, at each frame and camera, a two-component 1-D Gaussian mixture fitted by
EM to the intensities of the fly's pixels splits them at the local minimum of the mixture
density between the two means: the opaque body below it, the translucent appendages
(wings, legs) above it.

flytrack works in *transmission*: the frame divided by the background (1 = background,
0 = black). That is the paper's intensity normalised by the back-light, so vignetting and
static clutter (the pipette) divide out, and one threshold serves the whole image.

Decisions (where the paper is thin):

- Background: the recording's background image when given; otherwise the per-pixel 95th
  percentile of up to 64 frames spread over the recording, scaled back by the median ratio
  of the frames to it (which removes the percentile's noise bias of +1.6 sigma). The fly
  is darker than the back-light, so a pixel is right as long as the fly covers it in fewer
  than 95 % of those frames: a fly that climbs along a camera's axis stays over the same
  pixels for most of a take-off.
- Noise: sigma of the transmission from the median absolute deviation of a frame's
  transmission from 1 (robust to the fly, which covers a few percent of the pixels).
- Foreground: transmission below ``1 - k sigma`` (k = 5 by default: one false pixel in
  about 3.5 million on Gaussian noise), closed with a 3 x 3 square to fill pinholes, and
  the connected components that are not specks (at least ``min_area_px`` pixels and
  ``min_area_fraction`` of the largest). A blurred edge is then placed where the
  transmission is halfway between the background and the appendage mode, the
  position of a step edge under symmetric blur.
- Body: foreground below the threshold, opened with a disc a fifth of the body's
  half-thickness across (measured in the mask, so independent of the image scale) so that
  thin dark structures (legs, wing veins, overlapping wings) stay appendages.
- Not bimodal (wings edge-on, the fly out of focus or out of view): the last good threshold
  is kept and the frame's status says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .errors import InputError

__all__ = [
    "STATUSES",
    "Mixture",
    "SegmentConfig",
    "Segmentation",
    "Segmenter",
    "estimate_background",
    "estimate_noise",
    "fit_mixture",
    "fit_mixture_histogram",
    "mixture_threshold",
]

#: per-frame statuses, from good to bad
STATUSES = ("ok", "kept_threshold", "no_fly", "bad_frame")

_KERNEL3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class SegmentConfig:
    """Options of the segmentation; every one is relative to the image's own statistics."""

    k_sigma: float = 5.0
    min_area_px: int = 6
    min_area_fraction: float = 0.02
    half_contrast_edge: bool = True
    bins: int = 128
    history_frames: float = 8.0
    thin_fraction: float = 0.2
    histogram_valley: bool = True
    em_iterations: int = 25
    min_weight: float = 0.03
    background_frames: int = 64
    background_percentile: float = 95.0
    max_foreground_fraction: float = 0.25
    margin_px: int = 3

    def __post_init__(self):
        if not self.k_sigma > 0:
            raise InputError(f"Expected k_sigma > 0, got {self.k_sigma}")
        if not 0 < self.background_percentile < 100:
            raise InputError(
                f"Expected background_percentile in (0, 100), got {self.background_percentile}"
            )
        if not 0 < self.max_foreground_fraction <= 1:
            raise InputError(
                f"Expected max_foreground_fraction in (0, 1], got {self.max_foreground_fraction}"
            )


# -- background and noise ----------------------------------------------------------------------
def estimate_background(frames, n_frames: int, *, samples: int = 64,
                        percentile: float = 95.0) -> np.ndarray:
    """Per-pixel ``percentile`` of up to ``samples`` frames spread over the recording,
    scaled back by the noise's bias.

    ``frames`` is anything indexable by frame number (a FrameSource, a list, an array).
    Returns float32 in the frames' own units.
    """
    if n_frames < 1:
        raise InputError(f"Expected at least one frame to estimate a background, got {n_frames}")
    idx = np.unique(np.linspace(0, n_frames - 1, min(samples, n_frames)).round().astype(int))
    stack = np.stack([np.asarray(frames[int(i)], dtype=np.float32) for i in idx])
    high = np.percentile(stack, percentile, axis=0).astype(np.float32)
    if len(idx) < 3:
        return high
    # a high percentile of noise sits above its mean: scale it back by the median ratio of
    # the samples to it (the background dominates the pixels, so that median is noise's)
    sub = stack[:, ::3, ::3]
    ref = np.maximum(high[::3, ::3], 1e-6)
    ratio = float(np.median(sub / ref))
    return (high * min(ratio, 1.0)).astype(np.float32)


def estimate_noise(frame: np.ndarray, background: np.ndarray, *, step: int = 2) -> float:
    """Robust standard deviation of the transmission ``frame / background`` (MAD * 1.4826)."""
    f = np.asarray(frame, dtype=np.float32)[::step, ::step]
    b = np.asarray(background, dtype=np.float32)[::step, ::step]
    ok = b > 0
    if not ok.any():
        return float("nan")
    r = f[ok] / b[ok]
    med = np.median(r)
    return float(1.4826 * np.median(np.abs(r - med)))


# -- the mixture -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Mixture:
    """Two 1-D Gaussians: means, standard deviations and weights, component 0 the darker."""

    mean: tuple[float, float]
    std: tuple[float, float]
    weight: tuple[float, float]

    def density(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)[..., None]
        m, s, w = (np.asarray(a) for a in (self.mean, self.std, self.weight))
        return np.sum(w * np.exp(-0.5 * ((x - m) / s) ** 2) / (s * np.sqrt(2 * np.pi)), -1)


def fit_mixture(values: np.ndarray, *, init: Mixture | None = None, bins: int = 128,
                lo: float = 0.0, hi: float = 1.0, iterations: int = 25,
                tol: float = 1e-5) -> Mixture:
    """Fit two Gaussians to 1-D ``values`` by EM on their histogram (``bins`` bins).

    Binning makes each iteration cost O(bins), whatever the number of pixels; with a bin
    width of 1/128 of the range the fit is as good as on the raw values for this purpose.
    ``init`` warm-starts the fit (the previous frame's mixture).
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size < 4:
        raise InputError(f"Expected at least 4 values to fit a mixture, got {v.size}")
    counts, edges = np.histogram(v, bins=bins, range=(lo, hi))
    return fit_mixture_histogram(counts, lo=lo, hi=hi, init=init, iterations=iterations,
                                 tol=tol)


def fit_mixture_histogram(counts: np.ndarray, *, lo: float = 0.0, hi: float = 1.0,
                          init: Mixture | None = None, iterations: int = 25,
                          tol: float = 1e-5) -> Mixture:
    """EM for two Gaussians on a histogram: ``counts`` over equal bins from lo to hi."""
    n = np.asarray(counts, dtype=np.float64)
    bins = len(n)
    edges = np.linspace(lo, hi, bins + 1)
    x = 0.5 * (edges[1:] + edges[:-1])
    if not n.sum() > 0:
        raise InputError("Expected a histogram with some counts to fit a mixture, got none")
    width = edges[1] - edges[0]
    floor = width / 2  # a component narrower than a bin is not resolved
    if init is None:
        cdf = np.cumsum(n) / n.sum()
        q = x[np.searchsorted(cdf, [0.10, 0.75])]
        m = np.array([q[0], max(q[1], q[0] + 2 * width)])
        s = np.full(2, max((hi - lo) / 10, floor))
        w = np.array([0.5, 0.5])
    else:
        m, s, w = (np.array(a, dtype=float) for a in (init.mean, init.std, init.weight))
    total = n.sum()
    prev = -np.inf
    for _ in range(iterations):
        # E-step: responsibilities of each component for each bin
        pdf = w * np.exp(-0.5 * ((x[:, None] - m) / s) ** 2) / s
        tot = pdf.sum(1, keepdims=True) + 1e-300
        resp = pdf / tot
        ll = float(n @ np.log(tot[:, 0]))
        # M-step
        nk = n @ resp + 1e-12
        w = nk / total
        m = (n * x) @ resp / nk
        s = np.sqrt(np.maximum((n * x * x) @ resp / nk - m * m, 0.0) + width**2 / 12)
        s = np.maximum(s, floor)
        if abs(ll - prev) < tol * max(abs(ll), 1.0):
            break
        prev = ll
    order = np.argsort(m)
    return Mixture(tuple(m[order]), tuple(s[order]), tuple(w[order]))


def mixture_threshold(mix: Mixture, *, min_weight: float = 0.03,
                      samples: int = 256) -> float | None:
    """The local minimum of the mixture density between its two means, or None.

    None when the mixture is not bimodal: one component too light (weight below
    ``min_weight``) or no interior minimum between the means.
    """
    (m0, m1), (w0, w1) = mix.mean, mix.weight
    if min(w0, w1) < min_weight or not m1 > m0:
        return None
    x = np.linspace(m0, m1, samples)
    d = mix.density(x)
    i = int(np.argmin(d))
    if i == 0 or i == samples - 1:
        return None
    if d[i] > 0.95 * min(d[0], d[-1]):  # a shoulder, not a valley
        return None
    return float(x[i])


def histogram_valley(counts: np.ndarray, mix: Mixture, *, lo: float, hi: float,
                     default: float, smooth_bins: float = 1.5, depth: float = 0.7) -> float:
    """The first valley of the (lightly smoothed) histogram above the body's peak.

    Two Gaussians of very different widths put their density minimum next to the narrower
    one; the histogram's own valley is where the two classes of pixels part. The body's
    peak is the tallest clear peak (at least a fifth of the tallest of all) no lighter than
    the dark component's mean plus one standard deviation; going up from it, the
    first local maximum whose valley is deeper than ``depth`` times its height ends the
    body, and the valley's lowest bin is the threshold. Overlapping wings (a darker
    appendage mode) thus stay appendages. Falls back to ``default`` (the mixture's minimum)
    when there is no such valley.
    """
    n = np.asarray(counts, dtype=np.float64)
    bins = len(n)
    k = np.arange(-4, 5)
    kern = np.exp(-0.5 * (k / smooth_bins) ** 2)
    sm = np.convolve(n, kern / kern.sum(), mode="same")
    x = lo + (np.arange(bins) + 0.5) * (hi - lo) / bins
    top = np.flatnonzero(x <= max(mix.mean[1], default))
    if top.size < 3:
        return default
    # the body's peak: the tallest clear peak within the dark component's mean + 1 sd
    inner = sm[1:-1]
    peaks = np.flatnonzero((inner > sm[:-2]) & (inner >= sm[2:]) & (inner >= 0.2 * sm.max())) + 1
    peaks = peaks[x[peaks] <= min(mix.mean[0] + mix.std[0], default)]
    if peaks.size == 0:
        return default
    p0 = int(peaks[np.argmax(sm[peaks])])
    lowest = p0
    for i in range(p0 + 1, top[-1] + 1):
        if sm[i] < sm[lowest]:
            lowest = i
        elif sm[lowest] < depth * sm[i] and lowest > p0:
            return float(x[lowest])
    return default


# -- per frame ---------------------------------------------------------------------------------
@dataclass
class Segmentation:
    """One frame of one camera, segmented.

    ``box`` (x0, y0, x1, y1) is the region the masks cover; ``foreground`` and ``body`` are
    bool arrays of that region's size (appendages = foreground & ~body).
    """

    box: tuple[int, int, int, int]
    foreground: np.ndarray
    body: np.ndarray
    threshold: float
    status: str
    mixture: Mixture | None = None
    message: str = ""
    image_shape: tuple[int, int] = (0, 0)
    transmission: np.ndarray | None = None  # float32 over the box: frame / background

    @property
    def appendages(self) -> np.ndarray:
        return self.foreground & ~self.body

    @property
    def n_foreground(self) -> int:
        return int(self.foreground.sum())

    @property
    def n_body(self) -> int:
        return int(self.body.sum())

    def full(self, which: str = "foreground") -> np.ndarray:
        """A mask (``foreground``, ``body`` or ``appendages``) at the full image size."""
        out = np.zeros(self.image_shape, bool)
        x0, y0, x1, y1 = self.box
        out[y0:y1, x0:x1] = getattr(self, which)
        return out

    def labels(self) -> np.ndarray:
        """Full-size uint8 labels: 0 background, 1 appendage, 2 body."""
        out = np.zeros(self.image_shape, np.uint8)
        x0, y0, x1, y1 = self.box
        roi = out[y0:y1, x0:x1]
        roi[self.foreground] = 1
        roi[self.body] = 2
        return out


@dataclass
class Segmenter:
    """Segments the frames of one camera, warm-starting the mixture from frame to frame.

    Parameters
    ----------
    background : (H, W) array
        The back-lit background in the frames' units (any dtype).
    config : SegmentConfig
    noise : float, optional
        Standard deviation of the transmission; estimated from the first frame when None.
    name : str
        Used in messages.
    """

    background: np.ndarray
    config: SegmentConfig = field(default_factory=SegmentConfig)
    noise: float | None = None
    name: str = "camera"
    mixture: Mixture | None = None
    threshold: float | None = None
    history: np.ndarray | None = None

    def __post_init__(self):
        bg = np.asarray(self.background, dtype=np.float32)
        if bg.ndim != 2:
            raise InputError(f"{self.name}: expected a 2-D background, got shape {bg.shape}")
        if not np.all(np.isfinite(bg)) or bg.max() <= 0:
            raise InputError(f"{self.name}: expected a bright background, got an empty one")
        self.background = bg
        self._inv_bg = np.where(bg > 0, 1.0 / np.maximum(bg, 1e-6), 0.0).astype(np.float32)
        self._thr_img = None

    def _check(self, frame: np.ndarray) -> np.ndarray:
        f = np.asarray(frame)
        if f.shape != self.background.shape:
            raise InputError(
                f"{self.name}: expected a frame of the background's size "
                f"{self.background.shape[1]}x{self.background.shape[0]}, got "
                f"{f.shape[1] if f.ndim > 1 else '?'}x{f.shape[0] if f.ndim else '?'}"
            )
        return f

    def _prepare(self, frame: np.ndarray) -> None:
        if self.noise is None or not np.isfinite(self.noise):
            self.noise = estimate_noise(frame, self.background)
        sigma = max(float(self.noise), 1e-4)
        self._detect = 1.0 - self.config.k_sigma * sigma
        thr = self.background * np.float32(self._detect)
        if np.issubdtype(frame.dtype, np.integer):
            # f < t  <=>  f < ceil(t) for whole-number f: compare in the frame's own dtype
            top = np.iinfo(frame.dtype).max
            thr = np.clip(np.ceil(thr), 0, top).astype(frame.dtype)
        self._thr_img = np.ascontiguousarray(thr)

    def __call__(self, frame: np.ndarray) -> Segmentation:
        """Segment one frame (native dtype or float, the background's units)."""
        f = self._check(frame)
        cfg = self.config
        h, w = f.shape
        if self._thr_img is None:
            self._prepare(f)
        empty = Segmentation((0, 0, 0, 0), np.zeros((0, 0), bool), np.zeros((0, 0), bool),
                             self.threshold if self.threshold is not None else float("nan"),
                             "no_fly", self.mixture, image_shape=(h, w))
        if f.dtype != self._thr_img.dtype:
            f = f.astype(self._thr_img.dtype)
        cand = cv2.compare(f, self._thr_img, cv2.CMP_LT)
        n = cv2.countNonZero(cand)
        if n == 0:
            empty.message = "no pixel darker than the background"
            return empty
        if n > cfg.max_foreground_fraction * h * w:
            empty.status = "bad_frame"
            empty.message = (f"{100 * n / (h * w):.0f}% of the frame is darker than the "
                             "background: a dark, corrupt or mismatched frame")
            return empty
        x, y, bw, bh = cv2.boundingRect(cand)
        mgn = cfg.margin_px
        x0, y0 = max(x - mgn, 0), max(y - mgn, 0)
        x1, y1 = min(x + bw + mgn, w), min(y + bh + mgn, h)
        roi = cv2.morphologyEx(cand[y0:y1, x0:x1], cv2.MORPH_CLOSE, _KERNEL3)
        ncomp, lab, stats, _ = cv2.connectedComponentsWithStats(roi, connectivity=8)
        areas = stats[1:, cv2.CC_STAT_AREA]
        if areas.size == 0:
            empty.message = "no foreground component"
            return empty
        keep_min = max(cfg.min_area_px, cfg.min_area_fraction * areas.max())
        keep = np.zeros(ncomp, bool)
        keep[1:] = areas >= keep_min
        fg = keep[lab]
        if not fg.any():
            empty.message = f"only specks (largest {areas.max()} px)"
            return empty
        trans = f[y0:y1, x0:x1].astype(np.float32) * self._inv_bg[y0:y1, x0:x1]
        vals = trans[fg]
        status, message = "ok", ""
        mix = None
        if vals.size >= 8:
            # this frame's histogram plus the recent frames' (decaying): the fly's two
            # classes are stable over time, while a single view can lack one of them
            # for a few frames (wings edge-on)
            counts = np.bincount(
                np.clip((vals * (cfg.bins / self._detect)).astype(np.intp), 0, cfg.bins - 1),
                minlength=cfg.bins).astype(np.float64)
            if self.history is None or cfg.history_frames <= 0:
                self.history = counts
            else:
                self.history = self.history * (1.0 - 1.0 / cfg.history_frames) + counts
            mix = fit_mixture_histogram(self.history, lo=0.0, hi=float(self._detect),
                                        init=self.mixture, iterations=cfg.em_iterations)
            thr = mixture_threshold(mix, min_weight=cfg.min_weight)
            if thr is not None and cfg.histogram_valley:
                thr = histogram_valley(self.history, mix, lo=0.0, hi=float(self._detect),
                                       default=thr)
        else:
            thr = None
        if thr is None:
            if self.threshold is None:
                status = "kept_threshold"
                message = "fly pixels are not bimodal and there is no earlier threshold"
                thr = float("nan")
            else:
                status = "kept_threshold"
                message = "fly pixels are not bimodal: kept the last threshold"
                thr = self.threshold
            # a warm start from a degenerate fit would stick: restart the next frame cold
            mix_next = self.mixture
        else:
            self.threshold = thr
            mix_next = mix
        self.mixture = mix_next
        if cfg.half_contrast_edge and mix is not None and thr is not None and np.isfinite(thr):
            app = max(mix.mean[1], thr) if mix.mean[1] < self._detect else thr
            edge = 0.5 * (1.0 + app)
            if edge < self._detect:
                fg &= trans < edge
        body = fg & (trans < thr) if np.isfinite(thr) else np.zeros_like(fg)
        if body.any():
            body = _open_thin(body, cfg.thin_fraction)
        return Segmentation((x0, y0, x1, y1), fg, body, float(thr), status, mix, message,
                            (h, w), trans)


def _open_thin(body: np.ndarray, fraction: float) -> np.ndarray:
    """Remove from a body mask what is thinner than ``fraction`` of the body's thickness.

    The body's half-thickness is the largest distance from its outline; legs and other
    thin dark structures narrower than a fraction of it are opened away, whatever the
    image scale.
    """
    m = body.view(np.uint8)
    half = float(cv2.distanceTransform(m, cv2.DIST_L2, 3).max())
    r = max(1, int(round(fraction * half)))
    kern = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.morphologyEx(m, cv2.MORPH_OPEN, kern).astype(bool)


def make_segmenters(recording, config: SegmentConfig | None = None) -> list[Segmenter]:
    """A :class:`Segmenter` per camera of a recording (backgrounds given or estimated)."""
    config = config or SegmentConfig()
    out = []
    for c, src in enumerate(recording.frames):
        given = recording.background(c)  # in [0, 1], size checked against the frames
        if given is not None:
            bg = given * np.float32(src.max_value)  # the segmenter works in frame units
        else:
            bg = estimate_background(src, len(src), samples=config.background_frames,
                                     percentile=config.background_percentile)
        out.append(Segmenter(bg, config, name=recording.cameras[c].name))
    return out
