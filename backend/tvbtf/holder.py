"""The sample holder as the acquisition stages see it: its albedo layout, a rendered template,
and the alignment of that template to a camera image (ECC), which locates the markers to a
fraction of a pixel even where they are too small or oblique for ArUco to read.
"""

from __future__ import annotations

import cv2
import numpy as np

from .footage import Holder


class HolderScene:
    """Albedo of the holder (frame, markers, targets) and where the sample window is, in holder mm."""

    def __init__(self, holder: Holder):
        import cv2

        self.holder = holder
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, holder.marker_dictionary))
        bits = dictionary.markerSize + 2
        self.patterns = {m.id: cv2.aruco.generateImageMarker(dictionary, m.id, bits) > 0 for m in holder.markers}
        self.bits = bits

    def albedo(self, xy_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lambertian albedo (N,) of holder points and a mask (N,) of points in the sample window."""
        h = self.holder
        x, y = xy_mm[:, 0], xy_mm[:, 1]
        half = h.extent_mm / 2
        albedo = np.where((np.abs(x) <= half) & (np.abs(y) <= half), h.frame_albedo, 0.0)
        for m in h.markers:
            size = h.marker_size_mm
            u = (x - (m.centre_mm[0] - size / 2)) / size * self.bits
            v = ((m.centre_mm[1] + size / 2) - y) / size * self.bits
            inside = (u >= 0) & (u < self.bits) & (v >= 0) & (v < self.bits)
            cell = self.patterns[m.id][np.clip(v.astype(int), 0, self.bits - 1), np.clip(u.astype(int), 0, self.bits - 1)]
            albedo = np.where(inside, np.where(cell, h.marker_white, h.marker_black), albedo)
        for t in h.targets:
            half_t = h.target_size_mm / 2
            inside = (np.abs(x - t.centre_mm[0]) <= half_t) & (np.abs(y - t.centre_mm[1]) <= half_t)
            albedo = np.where(inside, t.albedo, albedo)
        window = (np.abs(x) <= h.window_mm[0] / 2) & (np.abs(y) <= h.window_mm[1] / 2)
        return np.where(window, 0.0, albedo), window

    def albedo_grid(self, xs_mm: np.ndarray, ys_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`albedo` over the grid of every (ys_mm[i], xs_mm[j]): (len(ys), len(xs)) albedo and
        window mask. Every region is an axis-aligned square, so each is painted over the rows and
        columns it covers instead of being tested at every point (the same values, ~25 x faster)."""
        h = self.holder
        xs, ys = np.asarray(xs_mm, float), np.asarray(ys_mm, float)
        albedo = np.zeros((len(ys), len(xs)))

        def square(cx, cy, half):
            return np.ix_(np.flatnonzero(np.abs(ys - cy) <= half), np.flatnonzero(np.abs(xs - cx) <= half))

        albedo[square(0.0, 0.0, h.extent_mm / 2)] = h.frame_albedo
        for m in h.markers:
            size = h.marker_size_mm
            u = (xs - (m.centre_mm[0] - size / 2)) / size * self.bits
            v = ((m.centre_mm[1] + size / 2) - ys) / size * self.bits
            cols = np.flatnonzero((u >= 0) & (u < self.bits))
            rows = np.flatnonzero((v >= 0) & (v < self.bits))
            cell = self.patterns[m.id][np.clip(v[rows].astype(int), 0, self.bits - 1)[:, None],
                                       np.clip(u[cols].astype(int), 0, self.bits - 1)[None, :]]
            albedo[np.ix_(rows, cols)] = np.where(cell, h.marker_white, h.marker_black)
        for t in h.targets:
            albedo[square(t.centre_mm[0], t.centre_mm[1], h.target_size_mm / 2)] = t.albedo
        window = np.zeros(albedo.shape, bool)
        rows = np.flatnonzero(np.abs(ys) <= h.window_mm[1] / 2)
        cols = np.flatnonzero(np.abs(xs) <= h.window_mm[0] / 2)
        window[np.ix_(rows, cols)] = True
        albedo[window] = 0.0
        return albedo, window


class HolderTemplate:
    """The holder's albedo rendered in holder millimetres at `mm_per_px`, with the mask of what
    alignment may use (everything but the sample window, whose content is unknown)."""

    def __init__(self, holder: Holder, mm_per_px: float, margin_mm: float = 4.0, supersample: int = 3):
        self.holder = holder
        self.scale = float(mm_per_px)
        half = holder.extent_mm / 2 + margin_mm
        self.origin = np.array([-half, half])  # holder mm of the template's top-left corner
        n = int(np.ceil(2 * half / self.scale))
        self.size = (n, n)
        s = supersample
        offs = (np.arange(s) + 0.5) / s
        u = (np.arange(n)[:, None] + offs[None, :]).ravel()
        albedo, window = HolderScene(holder).albedo_grid(self.origin[0] + u * self.scale, self.origin[1] - u * self.scale)
        # the supersampled grid: row index = y * s + sy, column = x * s + sx
        self.image = albedo.reshape(n, s, n, s).mean(axis=(1, 3)).astype(np.float32)
        win = window.reshape(n, s, n, s).any(axis=(1, 3))
        grow = max(1, int(np.ceil(1.0 / self.scale)))
        win = cv2.dilate(win.astype(np.uint8), np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
        self.mask = (1 - win).astype(np.uint8)

    def to_holder(self) -> np.ndarray:
        """3 x 3: template pixel (x, y, 1) -> holder mm (X, Y, 1); pixel centres at integers."""
        s = self.scale
        return np.array([[s, 0, self.origin[0] + 0.5 * s], [0, -s, self.origin[1] - 0.5 * s], [0, 0, 1.0]])


_TEMPLATES: dict = {}


def _unit_template(holder: Holder) -> HolderTemplate:
    """The 1 mm/px template that the coarse search and the highlight cap use, built once per
    holder and process (rendering it costs more than the search itself)."""
    key = repr(holder)  # a dataclass: its repr lists every field
    if key not in _TEMPLATES:
        _TEMPLATES.clear()
        _TEMPLATES[key] = HolderTemplate(holder, 1.0)
    return _TEMPLATES[key]


def holder_homography(K: np.ndarray, R: np.ndarray, t_m: np.ndarray) -> np.ndarray:
    """3 x 3: holder mm (X, Y, 1) -> undistorted pixel, for a camera pose relative to the holder."""
    return K @ np.column_stack([R[:, 0] / 1000.0, R[:, 1] / 1000.0, np.asarray(t_m).reshape(3)])


def pose_from_homography(H: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera rotation and translation (m) relative to the holder from a holder-mm homography."""
    xs = np.linspace(-40, 40, 9)
    X, Y = np.meshgrid(xs, xs)
    obj = np.stack([X.ravel() / 1000.0, Y.ravel() / 1000.0, np.zeros(X.size)], 1)
    img = cv2.perspectiveTransform(np.stack([X.ravel(), Y.ravel()], 1).reshape(-1, 1, 2), H).reshape(-1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def template_scale(H: np.ndarray) -> float:
    """mm per template pixel: the image's finest sampling of the holder (at its centre), so the
    template never throws image detail away; at most 0.5 mm."""
    Hinv = np.linalg.inv(H)
    c = H @ np.array([0.0, 0.0, 1.0])
    c = c[:2] / c[2]
    def to_mm(p):
        q = Hinv @ np.array([p[0], p[1], 1.0])
        return q[:2] / q[2]
    dx = np.linalg.norm(to_mm(c + [1, 0]) - to_mm(c))
    dy = np.linalg.norm(to_mm(c + [0, 1]) - to_mm(c))
    return float(min(0.5, max(0.1, min(dx, dy) * 0.7)))


def coarse_shift(image: np.ndarray, H: np.ndarray, holder: Holder, rounds: int = 2) -> np.ndarray:
    """Correct a predicted homography by an image-space translation found by phase correlation of
    the rendered holder against the image. Nominal poses can be off by tens of pixels (more at
    grazing views, in holder millimetres), beyond ECC's basin of convergence."""
    h, w = image.shape
    template = _unit_template(holder)
    T = template.to_holder()
    img = image.astype(np.float32)
    frame = np.float32(holder.frame_albedo)
    for _ in range(rounds):
        A = H @ T
        rendered = cv2.warpPerspective(template.image, A, (w, h), flags=cv2.INTER_LINEAR)
        # The sample window's content is unknown (and often far brighter than the holder): paint a
        # generous region around its predicted place with the frame's level in both images, so
        # that neither the sample nor a shared mask edge decides the shift.
        window = cv2.warpPerspective((1 - template.mask).astype(np.uint8), A, (w, h), flags=cv2.INTER_NEAREST)
        window = cv2.dilate(window, np.ones((13, 13), np.uint8)) > 0
        # Both images scaled so their bright end (white marker cells, light targets) matches.
        level_a = max(float(np.percentile(rendered[~window], 99)), 1e-12)
        level_b = max(float(np.percentile(img[~window], 99)), 1e-12)
        a = cv2.GaussianBlur(np.where(window, frame / level_a, rendered / level_a), (5, 5), 0)
        b = cv2.GaussianBlur(np.where(window, frame / level_a, np.clip(img / level_b, 0, 1.5)), (5, 5), 0)
        (dx, dy), response = cv2.phaseCorrelate(a, b)
        if response < 0.03 or np.hypot(dx, dy) > 0.25 * min(w, h):
            break
        H = np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]]) @ H
        if np.hypot(dx, dy) < 0.5:
            break
    return H


def clip_sample_highlights(image: np.ndarray, H: np.ndarray, holder: Holder) -> np.ndarray:
    """Cap the image at twice the brightest of the holder's own surface (seen around the
    predicted sample window): a glossy sample can be thousands of times brighter than the
    frame, and blurring or interpolation would spread that over the markers."""
    h, w = image.shape
    template = _unit_template(holder)
    A = H @ template.to_holder()
    window = cv2.warpPerspective((1 - template.mask).astype(np.uint8), A, (w, h), flags=cv2.INTER_NEAREST)
    window = cv2.dilate(window, np.ones((15, 15), np.uint8)) > 0
    holder_px = cv2.warpPerspective(np.ones(template.image.shape, np.uint8), A, (w, h)) > 0
    frame = image[holder_px & ~window]
    if frame.size < 50:
        return image
    return np.minimum(image, 2.0 * float(np.percentile(frame, 99)))


def align_holder(image: np.ndarray, H_init: np.ndarray, holder: Holder, shading=None,
                 iterations: tuple[int, int] = (100, 30)) -> tuple[np.ndarray, float]:
    """Refine the homography holder mm -> undistorted image pixels by ECC against the holder's
    rendered albedo. `image` (H, W) float, undistorted, linear; `shading(X, Y)` optionally gives
    the expected irradiance pattern over the holder (divided out before matching).
    Returns the refined homography and ECC's correlation coefficient (0 if it failed).

    `iterations` caps the coarse and the fine pass. The fine pass rarely meets its tolerance:
    image noise keeps the correlation moving by more than 1e-7, and from iteration 30 to 100 the
    marker corners move by at most 0.016 px (the demo's rust, 12 cameras and steps) while the
    alignment takes 3 x longer."""
    image = clip_sample_highlights(image, H_init, holder)
    H_init = coarse_shift(image, H_init, holder)
    image = clip_sample_highlights(image, H_init, holder)
    template = HolderTemplate(holder, template_scale(H_init))
    T = template.to_holder()
    A = H_init @ T
    h, w = template.size[1], template.size[0]
    warped = cv2.warpPerspective(image.astype(np.float32), A, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    if shading is not None:
        ys, xs = np.mgrid[0:h, 0:w]
        pts = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 0)
        XY = (T @ pts)[:2]
        warped = warped / np.maximum(shading(XY[0], XY[1]).reshape(h, w), 1e-6).astype(np.float32)
    inside = cv2.warpPerspective(np.ones(image.shape, np.uint8), A, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    mask = (template.mask & inside).astype(np.uint8)
    # ECC blurs before it masks: keep the sample (specular sparkle, bright highlights) from
    # bleeding into the frame by painting the window with the holder's own level and clipping.
    holder_values = warped[mask > 0]
    if holder_values.size:
        level = float(np.median(holder_values))
        warped = np.where(mask > 0, np.clip(warped, 0, 3 * float(np.percentile(holder_values, 99))), level)
    W = np.eye(3, dtype=np.float32)
    rho = 0.0
    passes = ((max(5, int(4 / template.scale) | 1), 1e-5), (max(3, int(1.0 / template.scale) | 1), 1e-7))
    for (blur, eps), count in zip(passes, iterations):
        try:
            rho, W = cv2.findTransformECC(template.image, warped, W, cv2.MOTION_HOMOGRAPHY,
                                          (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, count, eps),
                                          mask, blur)
        except cv2.error:
            return H_init, 0.0
    H = A @ W.astype(np.float64) @ np.linalg.inv(T)
    return H / H[2, 2], float(rho)
