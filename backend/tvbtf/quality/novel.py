"""A package against the true material at (view, light) pairs the dome did not measure:
`tvbtf eval PKG --reference REF --novel N`.

What a render shows between the dome's directions is the decoder's answer there; the dome's
own pairs say nothing about it. Here N seeded random pairs, uniform over the cap
theta <= 75 degrees for both directions, are decoded at every texel centre, at the measured
ages and half-way between them, and compared with the material model's exact reflectance
(tvbtf.simulation.materials.reflectance):

- rel_rmse: ||decoded - true|| / ||true|| over texels, pairs and channels;
- far_rel_rmse: the same of the texel means (what a distant object shows);
- de2000_mean: the mean CIEDE2000 (colour-science) over texels and pairs, the reflectance
  factors read as linear Rec.709 with white = 1 (D65), negative decoded values clipped to 0.

Both for the package's decode and for its BTF-only decode (Decoder(analytic="tabulated"):
the analytic layer, if any, interpolated between the measured directions like the residual,
i.e. the same data without the layer's help); for a package without an analytic layer the
two are the same. A layered package also reports `layer_only`: the analytic layer alone
(Decoder(residual=False)), which is what world light and the node group's Detail 0 show.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..format.errors import TvbtfError

MAX_THETA = 75.0


def novel_pairs(count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) views and lights, independent and uniform over the cap theta <= MAX_THETA."""
    from ..common.directions import spherical_to_vectors

    rng = np.random.default_rng([seed, 19])

    def cap():
        theta = np.degrees(np.arccos(rng.uniform(np.cos(np.radians(MAX_THETA)), 1.0, count)))
        return spherical_to_vectors(theta, rng.uniform(0.0, 360.0, count))

    return cap(), cap()


def reference_material(reference: str, manifest):
    """The material model a REF names and a function taking its (R, R, 3) values onto the
    package's texels: `model:NAME:SEED[:LOBES]` (make_material's defaults, the package's resolution
    and ages) or simulated footage (the config in its ground_truth/truth.json)."""
    import json

    from ..simulation.materials import LOBE_SHAPES, MATERIALS, make_material
    from .evaluate import texel_area_average_at

    ages = [s.age for s in manifest.steps]
    if reference.startswith("model:"):
        parts = reference.split(":")
        if (len(parts) not in (3, 4) or parts[1] not in MATERIALS or not parts[2].lstrip("-").isdigit()
                or (len(parts) == 4 and parts[3] not in LOBE_SHAPES)):
            raise TvbtfError("--reference", f"{reference!r} is not model:NAME:SEED[:LOBES] with NAME one of "
                                            f"{', '.join(MATERIALS)} and LOBES one of {', '.join(LOBE_SHAPES)}")
        name, seed, resolution = parts[1], int(parts[2]), manifest.width
        lobes = parts[3] if len(parts) == 4 else None  # the material's default
    else:
        path = Path(reference) / "ground_truth" / "truth.json"
        if not path.is_file():
            raise TvbtfError("--reference", f"{reference} is neither model:NAME:SEED nor simulated footage "
                                            f"(no {path}): --novel needs the material's model")
        config = json.loads(path.read_text())["config"]
        name, seed, resolution = config["material"], int(config["seed"]), int(config["resolution"])
        lobes = config.get("lobes", "ggx")  # footage simulated before lobe shapes were a choice
    if manifest.width != manifest.height:
        raise TvbtfError(manifest.material_name, "--novel needs a square texel grid")
    try:
        material = make_material(name, resolution, seed=seed, ages=ages, lobes=lobes)
    except ValueError as exc:
        raise TvbtfError("--reference", str(exc)) from None
    h, w = manifest.height, manifest.width
    if resolution == w:
        return material, lambda values: values
    return material, lambda values: texel_area_average_at(values, h, w)


def _lab(rgb: np.ndarray) -> np.ndarray:
    import colour

    xyz = colour.RGB_to_XYZ(np.maximum(rgb, 0.0), colour.RGB_COLOURSPACES["ITU-R BT.709"], apply_cctf_decoding=False)
    return colour.XYZ_to_Lab(xyz, colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"])


def _figures(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """estimate, truth (pairs, texels, 3)."""
    import colour

    far_est, far_true = estimate.mean(1), truth.mean(1)
    de = colour.delta_E(_lab(estimate), _lab(truth), method="CIE 2000")
    return {"rel_rmse": float(np.linalg.norm(estimate - truth) / np.linalg.norm(truth)),
            "far_rel_rmse": float(np.linalg.norm(far_est - far_true) / np.linalg.norm(far_true)),
            "de2000_mean": float(np.mean(de))}


def novel_eval(package_path, reference: str, count: int, seed: int = 0, mode: str = "linear",
               components: int | None = None) -> dict:
    """The figures above per age (measured and half-way), and their worst over measured ages
    and over half-way ages, for the package and its BTF-only decode."""
    import warnings

    from ..package.decode import Decoder
    from ..package.io import open_package
    from ..simulation.materials import reflectance

    with open_package(package_path) as pkg:
        m = pkg.manifest
        material, resample = reference_material(str(reference), m)
        views, lights = novel_pairs(count, seed)
        h, w = m.height, m.width
        ys, xs = np.mgrid[0:h, 0:w]
        uv = np.stack([(xs.ravel() + 0.5) / w, 1.0 - (ys.ravel() + 0.5) / h], -1)  # row 0 at the top
        decoders = {"package": Decoder(pkg, components, mode), "btf_only": Decoder(pkg, components, mode,
                                                                                   analytic="tabulated")}
        if pkg.has_analytic:
            decoders["layer_only"] = Decoder(pkg, components, mode, residual=False)
        ages = list(m.ages)
        between = [0.5 * (a + b) for a, b in zip(ages, ages[1:])]
        rows = []
        for age, measured in [(a, True) for a in ages] + [(a, False) for a in between]:
            state = material.state(age)
            truth = np.stack([resample(reflectance(state, views[k], lights[k:k + 1])[0]).reshape(-1, 3)
                              for k in range(count)])  # (pairs, texels, 3)
            row = {"age": float(age), "measured": measured}
            for name, decoder in decoders.items():
                q = len(uv)
                est = decoder.decode(np.tile(uv, (count, 1)), np.repeat(views, q, 0), np.repeat(lights, q, 0), age)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # colour-science's domain-range notices
                    row[name] = _figures(est.reshape(count, q, 3).astype(np.float64), truth)
            rows.append(row)
    out = {"package": str(package_path), "reference": str(reference), "pairs": count, "seed": seed,
           "max_theta_deg": MAX_THETA, "interpolation": mode, "analytic_layer": pkg.analytic_model if pkg.has_analytic else None, "ages": rows}
    for which, measured in (("measured", True), ("between", False)):
        chosen = [r for r in rows if r["measured"] == measured]
        if chosen:
            out[f"worst_{which}"] = {name: {k: max(r[name][k] for r in chosen) for k in chosen[0][name]}
                                     for name in decoders}
    return out
