"""Conversion between TV-BTF packages and Bonn UBO2014 DFMF `.btf` files.

Export writes one time step; the package's mean becomes one extra component (angular
factor = mean, spatial factor = 1), so the Bonn reconstruction sum_k U * SxV equals the
package's exactly (up to the scalar precision). Import folds the file's linear colour
model and, where needed, the light cosine into the factors and re-orthogonalises them
(QR + a small SVD), which is exact: no component is dropped unless asked for.

A package with an analytic layer (format version 4) exports its whole appearance at the
measured directions, the layer tabulated there plus the residual. That sum is not of low
rank, so it is factorized again by exact PCA (`components` per channel, by default the
package's own) and the export's relative error against the sum is reported.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..common.atomic import atomic_file
from ..common.directions import direction_set, spherical_to_vectors
from ..format.bonn import BonnBTF, BonnChannel, read_bonn, write_bonn
from ..format.errors import PackageError
from ..format.schema import TimeStep
from .io import ChannelFactors, Package, PackageContent, write_package

HALF_MAX = 65504.0


def whole_appearance(package: Package, step: int, components: int | None = None) -> tuple[list, float]:
    """Per channel the factors of step `step`'s appearance at the measured directions, and the
    relative error of those factors against it: the package's own factors and 0 without an
    analytic layer; with one, exact PCA at `components` of layer + residual."""
    m = package.manifest
    if not package.has_analytic:
        return [package.factors(step, ch) for ch in range(len(m.channels))], 0.0
    from ..shading.layer import tabulate

    layer = tabulate(package.analytic(step), m.views.vectors, m.lights.vectors,
                     package.analytic_model)  # (N, V, L, 3)
    out, err, total = [], 0.0, 0.0
    for ch in range(3):
        f = package.factors(step, ch)
        whole = f.reconstruct().astype(np.float64) + layer[..., ch].reshape(m.height, m.width, len(m.views),
                                                                            len(m.lights))
        c = min(components or f.components, whole.shape[0] * whole.shape[1], whole.shape[2] * whole.shape[3])
        g = _exact_pca(whole, c)
        err += float(np.sum((g.reconstruct().astype(np.float64) - whole) ** 2))
        total += float(np.sum(whole ** 2))
        out.append(g)
    return out, float(np.sqrt(err / total)) if total > 0 else 0.0


def _exact_pca(values: np.ndarray, c: int) -> ChannelFactors:
    """Rank-c mean-centred PCA of (H, W, V, L) values, exact (the eigendecomposition of the
    smaller Gram matrix in float64); the package's own conventions, without its compressor
    (the package layer does not reach into compression)."""
    h, w, v, l = values.shape
    m = values.reshape(h * w, v * l).astype(np.float64)
    mean = m.mean(axis=0)
    centred = m - mean
    wide = centred.shape[0] <= centred.shape[1]
    evals, evecs = np.linalg.eigh(centred @ centred.T if wide else centred.T @ centred)
    order = np.argsort(evals)[::-1][:c]
    sigma = np.sqrt(np.clip(evals[order], 0.0, None))
    safe = np.where(sigma > 0, sigma, 1.0)
    if wide:
        spatial = evecs[:, order]
        angular = centred.T @ spatial / safe
    else:
        angular = evecs[:, order]
        spatial = centred @ angular / safe
    return ChannelFactors(mean.reshape(v, l).astype(np.float32), sigma, spatial.reshape(h, w, c).astype(np.float32),
                          angular.reshape(v, l, c).astype(np.float32))


def package_to_bonn(package: Package, step: int, components: int | None = None) -> tuple[BonnBTF, float]:
    """The Bonn file of step `step` and its relative error against the package's appearance at
    the measured directions (0 unless the package has an analytic layer, see whole_appearance)."""
    m = package.manifest
    if not 0 <= step < len(m.steps):
        raise PackageError(package.path, f"has no step {step} (steps 0 to {len(m.steps) - 1})")
    if tuple(m.channels) != ("R", "G", "B"):
        raise PackageError(package.path, f"has channels {m.channels}; Bonn export needs R, G, B")
    factors, rel_error = whole_appearance(package, step, components)
    channels = []
    for ch in range(3):
        f = factors[ch]
        c = f.components
        angular = f.angular.reshape(-1, c)
        # File texel rows count from the bottom of the image (as btf-extractor shows them).
        spatial = f.spatial[::-1].reshape(-1, c).astype(np.float64) * f.singular_values
        U = np.concatenate([angular, f.mean.reshape(-1, 1)], axis=1).astype(np.float32)
        SxV = np.concatenate([spatial, np.ones((spatial.shape[0], 1))], axis=1).astype(np.float32)
        mean_norm = float(np.linalg.norm(f.mean) * np.sqrt(spatial.shape[0]))
        S = np.concatenate([f.singular_values, [mean_norm]]).astype(np.float32)
        channels.append(BonnChannel(S=S, U=U, SxV=SxV))
    angles = lambda d: np.radians(d.angles_deg()).astype(np.float32)
    return BonnBTF(
        views=angles(m.views), lights=angles(m.lights), width=m.width, height=m.height, channels=channels,
        cosine_flag=1, pixels_per_mm=float(m.width / m.size_mm[0]),
        measurement_setup=f"tvbtf: {m.material_name}"[:79],
        light_source=f"step {step}: age {m.steps[step].age:g} {m.time_unit} {m.steps[step].label}"[:79],
        xml="",
    ), rel_error


def export_btf(package: Package, step: int, dest: str | os.PathLike, half: bool = True,
               overwrite: bool = False, components: int | None = None) -> float:
    """Write step `step` of `package` as a Bonn DFMF .btf (half floats unless `half` is False);
    returns the factors' relative error against the package's appearance (see whole_appearance)."""
    btf, rel_error = package_to_bonn(package, step, components)
    if half:
        peak = max(float(np.abs(a).max()) for ch in btf.channels for a in (ch.U, ch.SxV))
        if peak > HALF_MAX:
            raise PackageError(package.path, f"has factor values up to {peak:.4g}, beyond half-float range; "
                                             "export with --float32")
    with atomic_file(dest, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as f:
            write_bonn(f, btf, scalar_size=2 if half else 4)
    return rel_error


def bonn_to_content(btf: BonnBTF, source: str, material: str, age: float = 0.0, unit: str = "step",
                    label: str = "", components: int | None = None, size_mm: float | None = None,
                    ignore_rotations: bool = False) -> PackageContent:
    """The package content equal to a Bonn file's reconstruction (one time step)."""
    if btf.rotations is not None and len(btf.rotations) and not ignore_rotations:
        eye = np.broadcast_to(np.eye(3, dtype=np.float32), btf.rotations.shape)
        if not np.allclose(btf.rotations, eye, atol=1e-6):
            raise PackageError(source, f"stores {len(btf.rotations)} local frame rotations, which a TV-BTF "
                                       "package cannot represent; pass --ignore-rotations to import without them")
    A, b = btf.color_map(source)
    views = _directions(btf.views, source, "view")
    lights = _directions(btf.lights, source, "light")
    w, h = btf.width, btf.height
    n_v, n_l = len(views), len(lights)
    cos_light = np.tile(lights.vectors[:, 2], n_v)  # row v * L + l
    rows = []
    for j in range(3):
        lefts, rights, mean = [], [], np.full(n_v * n_l, b[j])
        for i, ch in enumerate(btf.channels):
            if A[j, i] == 0:
                continue
            U = ch.U.astype(np.float64) * A[j, i]
            SxV = ch.SxV.astype(np.float64)
            col_mean = SxV.mean(axis=0)
            mean += U @ col_mean
            lefts.append(U)
            rights.append(SxV - col_mean)
        if not lefts:  # a colour transform row of zeros: this channel is its constant mean
            lefts, rights = [np.zeros((n_v * n_l, 1))], [np.zeros((w * h, 1))]
        if btf.cosine_flag == 0:  # data without the light cosine: put it in, as packages define
            mean = mean * cos_light
            lefts = [L * cos_light[:, None] for L in lefts]
        try:
            angular, sigma, spatial = _thin_svd(np.concatenate(lefts, axis=1), np.concatenate(rights, axis=1),
                                                components)
        except np.linalg.LinAlgError as e:
            raise PackageError(source, f"factors of output channel {'RGB'[j]} cannot be decomposed ({e})") from None
        spatial = spatial.reshape(h, w, -1)[::-1]  # file rows count from the bottom
        with np.errstate(over="ignore"):
            mean32 = mean.reshape(n_v, n_l).astype(np.float32)
        if not (np.isfinite(mean32).all() and np.isfinite(sigma).all()):
            raise PackageError(source, f"output channel {'RGB'[j]} overflows float32 after the colour model "
                                       f"(mean up to {np.abs(mean).max():.3g})")
        rows.append(ChannelFactors(
            mean=mean32, singular_values=sigma,
            spatial=np.ascontiguousarray(spatial, dtype=np.float32),
            angular=angular.reshape(n_v, n_l, -1).astype(np.float32),
        ))
    ppmm = float(btf.pixels_per_mm)
    usable = math.isfinite(ppmm) and ppmm > 0 and 0 < w / ppmm < math.inf
    width_mm = size_mm if size_mm else (w / ppmm if usable else float(w))
    return PackageContent(
        material_name=material, size_mm=(width_mm, width_mm * h / w), views=views, lights=lights,
        time_unit=unit, steps=[TimeStep(float(age), label)], factors=[rows],
        material_description=" / ".join(s for s in (btf.measurement_setup, btf.image_sensor, btf.light_source) if s),
    )


def _thin_svd(left: np.ndarray, right: np.ndarray, components: int | None):
    """SVD of left @ right.T from its factors: (U, sigma, V) with orthonormal U, V, sigma sorted."""
    ql, rl = np.linalg.qr(left)
    qr, rr = np.linalg.qr(right)
    p, sigma, qt = np.linalg.svd(rl @ rr.T)
    keep = int(np.sum(sigma > sigma[0] * 1e-7)) if sigma[0] > 0 else 1
    if components:
        keep = min(keep, components)
    keep = max(keep, 1)
    U = ql @ p[:, :keep]
    V = qr @ qt[:keep].T
    # Fix signs (largest spatial entry positive) so repeated imports give identical bytes.
    flip = np.sign(V[np.argmax(np.abs(V), axis=0), np.arange(keep)])
    flip[flip == 0] = 1
    return U * flip, sigma[:keep], V * flip


def _directions(angles: np.ndarray, source: str, what: str):
    angles = angles.astype(np.float64)  # in float32 a huge angle in degrees overflows to Inf
    vectors = spherical_to_vectors(np.degrees(angles[:, 0]), np.degrees(angles[:, 1]))
    if (vectors[:, 2] <= 0).any():
        raise PackageError(source, f"has a {what} direction at or below the horizon (theta >= 90 degrees)")
    try:
        return direction_set(f"bonn-{what}s-{len(vectors)}", vectors)
    except ValueError as e:
        raise PackageError(source, f"{what} directions: {e}") from None


def import_btf(src: str | os.PathLike, dest: str | os.PathLike, material: str | None = None,
               overwrite: bool = False, **options) -> Path:
    src = os.fspath(src)
    btf = read_bonn(src)
    content = bonn_to_content(btf, src, material or Path(src).stem, **options)
    return write_package(dest, content, overwrite=overwrite)
