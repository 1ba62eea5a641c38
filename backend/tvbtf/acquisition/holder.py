"""The sample holder as the acquisition stages see it: its albedo layout, a rendered template,
the alignment of that template to a camera image (ECC), which finds the holder from where the
calibration predicts it even where the markers are too small or oblique for ArUco to read,
and the markers' fit in the raw HDR mosaic (MarkerModel), which places them to a few
hundredths of a pixel.
"""

from __future__ import annotations

import cv2
import numpy as np

from .footage import Holder
from .geometry import distort_pixels, undistort_pixels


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
    """The 1 mm/px template that the translation search and the highlight cap use, built once per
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


def translation_search(image: np.ndarray, H: np.ndarray, holder: Holder, radius: float = 0.25) -> np.ndarray:
    """Correct a predicted homography by the image-space translation, within `radius` x the
    image's smaller side, that best matches the rendered holder to the image (masked normalised
    cross-correlation, every integer shift tried; the sample window and a margin around it are
    left out, their content unknown and often far brighter). Nominal poses can be off by tens
    of pixels, beyond ECC's basin of convergence. A phase correlation did this before; its peak
    fell below its acceptance threshold on some views 20 px off (the 75 degree camera of seed
    7), where this search's best shift leaves ECC within 2-4 px of the holder."""
    h, w = image.shape
    template = _unit_template(holder)
    A = H @ template.to_holder()
    rendered = cv2.warpPerspective(template.image, A, (w, h), flags=cv2.INTER_LINEAR)
    inside = cv2.warpPerspective(np.ones(template.image.shape, np.uint8), A, (w, h), flags=cv2.INTER_NEAREST)
    window = cv2.warpPerspective((1 - template.mask).astype(np.uint8), A, (w, h), flags=cv2.INTER_NEAREST)
    mask = (inside > 0) & ~(cv2.dilate(window, np.ones((13, 13), np.uint8)) > 0)
    if mask.sum() < 100:
        return H  # the prediction puts (almost) none of the holder in view
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    r = int(radius * min(w, h))
    padded = cv2.copyMakeBorder(image.astype(np.float32), r, r, r, r, cv2.BORDER_CONSTANT, value=0)
    score = cv2.matchTemplate(padded[y0:y1 + 2 * r, x0:x1 + 2 * r], rendered[y0:y1, x0:x1].astype(np.float32),
                              cv2.TM_CCORR_NORMED, mask=mask[y0:y1, x0:x1].astype(np.float32))
    score = np.nan_to_num(score, nan=-1.0)
    dy, dx = np.unravel_index(int(np.argmax(score)), score.shape)
    return np.array([[1, 0, dx - r], [0, 1, dy - r], [0, 0, 1.0]]) @ H


# corners of a sound detection lie on one homography within this: thresholding puts the
# detector's corners up to ~2 px off the true ones (measured, seed 4), a misread marker tens of px
MARKER_FIT_PX = 3.0


def detect_markers(image: np.ndarray, holder: Holder, min_markers: int = 3) -> np.ndarray | None:
    """The homography holder mm -> image pixels from the holder's ArUco markers as OpenCV's
    detector finds them in `image` (undistorted, linear), wherever the holder lies: None where
    fewer than `min_markers` of the holder's own markers are read (small or grazing views), or
    where their corners do not fit one homography. The coarse step of align_holder: a
    prediction off by the holder's size is no longer beyond reach."""
    level = float(np.percentile(image, 99.5))
    if not np.isfinite(level) or level <= 0:
        return None
    # the detector thresholds 8-bit images; a gamma lifts the black cells out of the noise floor
    img8 = (255 * np.clip(image / level, 0, 1) ** (1 / 2.2)).astype(np.uint8)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, holder.marker_dictionary))
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, parameters).detectMarkers(img8)
    if ids is None:
        return None
    known = {m.id: m for m in holder.markers}
    found = [(known[int(i)], c.reshape(4, 2)) for i, c in zip(ids.ravel(), corners) if int(i) in known]
    if len({m.id for m, _ in found}) < min_markers or len(found) != len({m.id for m, _ in found}):
        return None  # too few, or one id read twice (a false detection)
    src = np.concatenate([holder.marker_corners_mm(m) for m, _ in found])  # in ArUco's corner order
    dst = np.concatenate([c for _, c in found]).astype(np.float64)
    H, _ = cv2.findHomography(src, dst, 0)
    if H is None:
        return None
    p = np.c_[src, np.ones(len(src))] @ H.T
    residual = np.linalg.norm(p[:, :2] / p[:, 2:] - dst, axis=1)
    return H / H[2, 2] if residual.max() <= MARKER_FIT_PX else None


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

    The start is the homography of the ArUco markers where three or more are read (detect_markers),
    else `H_init` moved by the best image-space translation (translation_search). With only a
    phase correlation from the prediction, seeds 4, 5 and 7 of the tiny dome refused cameras
    that saw the whole holder (its peak below threshold some 20 px off, or no rotation).

    `iterations` caps the coarse and the fine pass. The fine pass rarely meets its tolerance:
    image noise keeps the correlation moving by more than 1e-7, and from iteration 30 to 100 the
    marker corners move by at most 0.016 px (the demo's rust, 12 cameras and steps) while the
    alignment takes 3 x longer."""
    detected = detect_markers(image, holder)
    if detected is not None:
        H_init = detected
    else:  # markers too small or oblique to read: a translation from where the prediction puts it
        H_init = translation_search(clip_sample_highlights(image, H_init, holder), H_init, holder)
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


# ----------------------------------------------------------------------------- marker refinement


def _box_cover_2(centre: np.ndarray, half_width: np.ndarray, n_cells: int):
    """For 1-D boxes [centre - hw, centre + hw] (cell units, hw <= 0.5 so a box meets at most
    two cells): the first cell each box meets (N,), clipped to the grid, and the share of the
    box in it (N,); the rest lies in the next cell. Continuous in the centre, so the model
    below is smooth in the homography."""
    lo = centre - half_width
    first = np.floor(lo)
    share = np.clip((first + 1 - lo) / (2 * half_width), 0.0, 1.0)
    first = first.astype(np.int64)
    # outside the grid: the outermost ring (the grid is built with rings to spare)
    return np.clip(first, 0, n_cells - 2), np.where((first < 0) | (first > n_cells - 2), 1.0, share)


def _homography_from_points(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The homography taking four points to four points (float64, unlike cv2's float32 path)."""
    A, b = [], []
    for (x, y), (u, v) in zip(src, dst):
        A.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        A.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        b.extend([u, v])
    h = np.linalg.solve(np.array(A, float), np.array(b, float))
    return np.append(h, 1.0).reshape(3, 3)


class MarkerModel:
    """The raw pixels around the four corner markers, as the camera records them: each raw pixel
    integrates the holder's albedo over its footprint, mapped through the lens distortion and
    the homography, times the flash's shading; per marker and colour channel an unknown gain
    and offset (flash, white balance, flare). `fit` moves the homography so that this model
    matches the HDR mosaic: the markers located in the raw data themselves, without resampling
    the image (the ECC alignment compares a resampled, blurred image with a sharp template,
    which pulls grazing views' markers by up to 0.3 px)."""

    def __init__(self, mosaic: np.ndarray, usable: np.ndarray, H: np.ndarray, K: np.ndarray, dist: np.ndarray,
                 holder: Holder, shading=None, margin_mm: float = 1.5, pattern: str = "RGGB"):
        from .hdr import bayer_masks

        self.holder = holder
        self.scene = HolderScene(holder)
        h, w = mosaic.shape
        size, bits = holder.marker_size_mm, self.scene.bits
        self.cell = size / bits
        Hinv = np.linalg.inv(H)
        # raw pixels whose centre falls within a marker (plus margin) under the starting homography,
        # looked for in the raw-pixel box around each marker's outline
        channel_of = np.argmax(bayer_masks(2, 2, pattern).reshape(3, -1), axis=0).reshape(2, 2)
        self.pixels, self.groups, self.markers, self.samples, self.shade, self.half = [], [], [], [], [], []
        reach = size / 2 + margin_mm
        outline = np.concatenate([np.stack([np.linspace(-1, 1, 9), np.full(9, s)], 1) for s in (-1, 1)]
                                 + [np.stack([np.full(9, s), np.linspace(-1, 1, 9)], 1) for s in (-1, 1)])
        for m in holder.markers:
            box = distort_pixels(_apply(H, np.asarray(m.centre_mm) + reach * outline), K, dist)
            x0, y0 = np.maximum(np.floor(box.min(axis=0)).astype(int) - 1, 0)
            x1, y1 = np.minimum(np.ceil(box.max(axis=0)).astype(int) + 1, [w - 1, h - 1])
            if x1 < x0 or y1 < y0:
                continue
            ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
            c = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
            und = undistort_pixels(c, K, dist)  # fixed: the homography moves, the pixels do not
            mm = _apply(Hinv, und)
            near = ((np.abs(mm[:, 0] - m.centre_mm[0]) <= reach) & (np.abs(mm[:, 1] - m.centre_mm[1]) <= reach)
                    & (usable[ys.ravel(), xs.ravel()] > 0))
            self.pixels.append(ys.ravel()[near] * w + xs.ravel()[near])
            self.groups.append(channel_of[ys.ravel()[near] % 2, xs.ravel()[near] % 2])
            self.markers.append(m)
            self.samples.append(und[near])
            # The flash's shading is smooth and each pixel's footprint changes little over the
            # fit: both evaluated once, where the starting homography puts the pixels. The
            # footprint is the pixel square through the distortion's and the homography's
            # Jacobians, as a box of the same second moments along the holder's axes (in cells).
            c = c[near]
            ux = undistort_pixels(c + [0.5, 0], K, dist) - undistort_pixels(c - [0.5, 0], K, dist)
            uy = undistort_pixels(c + [0, 0.5], K, dist) - undistort_pixels(c - [0, 0.5], K, dist)
            q = np.concatenate([und[near], np.ones((len(c), 1))], 1) @ Hinv.T
            mm0 = q[:, :2] / q[:, 2:]
            self.shade.append(shading(mm0[:, 0], mm0[:, 1]) if shading is not None else np.ones(len(c)))
            a = Hinv[:2, :2][None] - mm0[:, :, None] * Hinv[2, :2][None, None, :]
            J = (a / q[:, 2:, None]) @ np.stack([ux, uy], 2)  # (N, 2, 2): footprint edge vectors, holder mm
            self.half.append(np.minimum(0.5 * np.sqrt((J ** 2).sum(axis=2)) / self.cell, 0.5))
        self.values = [mosaic.ravel()[idx].astype(np.float64) for idx in self.pixels]
        self.H0 = H.copy()
        e = holder.extent_mm / 2
        self.ref_mm = np.array([[-e, e], [e, e], [e, -e], [-e, -e]], float)  # the holder's corners
        self.ref_px = _apply(H, self.ref_mm)
        # the albedo per marker cell, with two rings of cells around it (frame, or beyond the
        # holder's edge), so that footprints reaching past the margin still see what is there
        self.ring = 2
        n = bits + 2 * self.ring
        cells = (np.arange(n) - self.ring + 0.5) * self.cell
        self.grids = {}
        for m in holder.markers:
            X = m.centre_mm[0] - size / 2 + cells
            Y = m.centre_mm[1] + size / 2 - cells
            gx, gy = np.meshgrid(X, Y)
            albedo, _ = self.scene.albedo(np.stack([gx.ravel(), gy.ravel()], 1))
            self.grids[m.id] = albedo.reshape(n, n)

    def homography(self, delta: np.ndarray) -> np.ndarray:
        """Holder mm -> undistorted pixels with the holder's four corners moved by delta (px)."""
        return _homography_from_points(self.ref_mm, self.ref_px + delta.reshape(4, 2))

    def residuals(self, delta: np.ndarray) -> np.ndarray:
        H = self.homography(delta)
        Hinv = np.linalg.inv(H)
        out = []
        for m, und, half, idx, values, groups, shade in zip(self.markers, self.samples, self.half, self.pixels,
                                                             self.values, self.groups, self.shade):
            if idx.size == 0:
                continue
            mm = _apply(Hinv, und)
            size = self.holder.marker_size_mm
            u = (mm[:, 0] - (m.centre_mm[0] - size / 2)) / self.cell + self.ring  # in cells
            v = ((m.centre_mm[1] + size / 2) - mm[:, 1]) / self.cell + self.ring
            grid = self.grids[m.id]
            iu, su = _box_cover_2(u, half[:, 0], grid.shape[1])
            iv, sv = _box_cover_2(v, half[:, 1], grid.shape[0])
            albedo = (sv * (su * grid[iv, iu] + (1 - su) * grid[iv, iu + 1])
                      + (1 - sv) * (su * grid[iv + 1, iu] + (1 - su) * grid[iv + 1, iu + 1]))
            model = albedo * shade
            # gain and offset per colour channel, in closed form (least squares of values on model)
            n = np.bincount(groups, minlength=3).astype(float)
            sx, sy = np.bincount(groups, model, 3), np.bincount(groups, values, 3)
            sxx, sxy = np.bincount(groups, model * model, 3), np.bincount(groups, model * values, 3)
            det = n * sxx - sx * sx
            ok = (n >= 3) & (det > 1e-12 * np.maximum(n * sxx, 1e-300))
            gain = np.where(ok, (n * sxy - sx * sy) / np.where(ok, det, 1.0), 0.0)
            offset = np.where(ok, (sy - gain * sx) / np.maximum(n, 1.0), 0.0)
            res = values - (gain[groups] * model + offset[groups])
            out.append(np.where(ok[groups], res, 0.0))
        return np.concatenate(out) if out else np.zeros(0)

    def fit(self, iterations: int = 10, step_px: float = 0.02, tol_px: float = 1e-3) -> tuple[np.ndarray, dict]:
        """Gauss-Newton on the holder corners' eight image coordinates; the refined homography and what
        the fit did. Keeps the starting homography if the fit does not lower the residual or
        wanders off (more than 2 px: not a refinement any more)."""
        delta = np.zeros(8)
        r = self.residuals(delta)
        start = cost = float(r @ r)
        for _ in range(iterations):
            J = np.empty((r.size, 8))
            for k in range(8):
                e = np.zeros(8)
                e[k] = step_px
                J[:, k] = (self.residuals(delta + e) - r) / step_px
            step, *_ = np.linalg.lstsq(J, -r, rcond=None)
            trial = delta + step
            r_trial = self.residuals(trial)
            c_trial = float(r_trial @ r_trial)
            if c_trial >= cost:
                break
            delta, r, cost = trial, r_trial, c_trial
            if np.abs(step).max() < tol_px:
                break
        moved = float(np.abs(delta.reshape(4, 2)).max()) if delta.any() else 0.0
        if not delta.any() or moved > 2.0 or cost >= start:
            return self.H0, {"refined": False, "moved_px": moved}
        H = self.homography(delta)
        return H / H[2, 2], {"refined": True, "moved_px": moved, "residual_ratio": float(np.sqrt(cost / start))}


def _apply(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    q = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ H.T
    return q[:, :2] / q[:, 2:]
