"""The numpy Principled BSDF (tvbtf.shading.principled) against its own definitions; the
comparison with Blender's render is in test_blender_render.py (tvbtf fidelity)."""

from __future__ import annotations

import numpy as np
import pytest

from tvbtf.common.directions import spherical_to_vectors
from tvbtf.shading.principled import (
    E_NODES, MODELS, Principled, evaluate, evaluate_schlick_coat, ggx_e_tables, ggx_reflection,
)


def _hemisphere(n: int = 600):
    """Directions and solid-angle weights over the upper hemisphere (uniform in cos theta and phi)."""
    c = (np.arange(n) + 0.5) / n
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    C, P = np.meshgrid(c, phi, indexing="ij")
    s = np.sqrt(1 - C * C)
    dirs = np.stack([s * np.cos(P), s * np.sin(P), C], -1).reshape(-1, 3)
    return dirs, np.full(dirs.shape[0], 2 * np.pi / dirs.shape[0])


@pytest.mark.parametrize("node", [12, 20, 31])
def test_a_white_lobes_albedo_is_the_visible_normal_table(node):
    """A white metal (F82 tint with F0 = 1 is 1 everywhere) integrated over the light
    hemisphere is the single-scatter albedo E, which the table gets by an independent
    quadrature over the visible normals: checks D's normalisation and Smith's G2."""
    rough = node / (E_NODES - 1)
    e_table, _ = ggx_e_tables()
    light, w = _hemisphere()
    metal = Principled(base_color=1.0, metallic=1.0, roughness=rough)
    for j in (8, 16, 28):
        mu = j / (E_NODES - 1)
        view = np.array([np.sqrt(1 - mu * mu), 0.0, mu])
        albedo = float(np.sum(evaluate(metal, view, light)[:, 0] * w))
        assert albedo == pytest.approx(e_table[j, node], abs=2e-3), (rough, mu)


def test_glossy_lobes_are_reciprocal_and_the_layering_is_not():
    rng = np.random.default_rng(0)
    v = spherical_to_vectors(rng.uniform(0, 80, 50), rng.uniform(0, 360, 50))
    l = spherical_to_vectors(rng.uniform(0, 80, 50), rng.uniform(0, 360, 50))
    for p in (Principled(base_color=(0.9, 0.5, 0.3), metallic=1.0, roughness=0.4, anisotropic=0.7,
                         anisotropic_rotation=0.1),
              Principled(base_color=0.0, roughness=0.3)):  # a black dielectric: the specular lobe alone
        f_vl = evaluate(p, v, l) / l[:, 2:3]
        f_lv = evaluate(p, l, v) / v[:, 2:3]
        np.testing.assert_allclose(f_vl, f_lv, rtol=1e-9)
    # the diffuse below the specular is dimmed by the specular's albedo toward the viewer only
    plastic = Principled(base_color=0.8, roughness=0.4)
    assert not np.allclose(evaluate(plastic, v, l) / l[:, 2:3], evaluate(plastic, l, v) / v[:, 2:3], rtol=1e-3)


def test_no_specular_is_lambert():
    v = spherical_to_vectors([10.0, 50.0], [0.0, 90.0])
    l = spherical_to_vectors([30.0, 70.0], [180.0, 10.0])
    base = np.array([0.7, 0.4, 0.2])
    got = evaluate(Principled(base_color=base, specular_ior_level=0.0, roughness=0.3), v, l)
    np.testing.assert_allclose(got, base * l[:, 2:3] / np.pi, rtol=1e-12)


def test_a_quarter_turn_of_the_tangent_swaps_the_axes():
    rng = np.random.default_rng(1)
    v = spherical_to_vectors(rng.uniform(0, 70, 40), rng.uniform(0, 360, 40))
    l = spherical_to_vectors(rng.uniform(0, 70, 40), rng.uniform(0, 360, 40))
    steel = dict(base_color=(0.6, 0.6, 0.62), metallic=1.0, roughness=0.4, anisotropic=0.9)
    turned = evaluate(Principled(**steel, anisotropic_rotation=0.25), v, l)
    quarter = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # coordinates in the turned frame
    np.testing.assert_allclose(turned, evaluate(Principled(**steel), v @ quarter.T, l @ quarter.T), rtol=1e-9)
    assert not np.allclose(turned, evaluate(Principled(**steel), v, l), rtol=1e-2)


def test_a_coat_of_index_one_is_no_coat_and_a_coat_dims_the_base():
    v = spherical_to_vectors([20.0, 60.0], [0.0, 45.0])
    l = spherical_to_vectors([35.0, 50.0], [180.0, 200.0])
    paint = dict(base_color=(0.05, 0.1, 0.5), roughness=0.5)
    bare = evaluate(Principled(**paint), v, l)
    np.testing.assert_allclose(evaluate(Principled(**paint, coat_weight=1.0, coat_ior=1.0), v, l), bare, rtol=1e-12)
    # away from the coat's highlight, the coat only takes light away from what lies below
    coated = evaluate(Principled(**paint, coat_weight=1.0, coat_roughness=0.05), v, l)
    assert np.all(coated < bare) and np.all(coated > 0.85 * bare)
    tinted = evaluate(Principled(**paint, coat_weight=1.0, coat_roughness=0.05, coat_tint=(1.0, 1.0, 0.5)), v, l)
    np.testing.assert_allclose(tinted[:, :2], coated[:, :2], rtol=1e-12)
    assert np.all(tinted[:, 2] < 0.6 * coated[:, 2])


@pytest.mark.parametrize("normal_map", [False, True])
@pytest.mark.parametrize("model", list(MODELS))
def test_the_torch_version_computes_the_same(model, normal_map):
    import torch

    from tvbtf.shading import principled_torch

    rng = np.random.default_rng(2)
    n = 400
    v = spherical_to_vectors(rng.uniform(0, 85, n), rng.uniform(0, 360, n))
    l = spherical_to_vectors(rng.uniform(0, 85, n), rng.uniform(0, 360, n))
    inputs = dict(base_color=rng.uniform(0, 1, (n, 3)), metallic=rng.uniform(0.01, 1, n),
                  roughness=rng.uniform(0.05, 1, n), ior=rng.uniform(1.2, 2.0, n),
                  specular_ior_level=rng.uniform(0.05, 1, n), specular_tint=rng.uniform(0.5, 1, (n, 3)),
                  anisotropic=rng.uniform(0.01, 1, n), anisotropic_rotation=rng.uniform(0, 1, n),
                  coat_weight=rng.uniform(0.01, 1, n), coat_roughness=rng.uniform(0.05, 1, n),
                  coat_ior=rng.uniform(1.1, 2.0, n), coat_tint=rng.uniform(0.5, 1, (n, 3)))
    if normal_map:  # tilted by up to 50 degrees: the glossy lobes' raised normal and the bump shadowing happen
        inputs["normal"] = spherical_to_vectors(rng.uniform(0, 50, n), rng.uniform(0, 360, n))
    want = MODELS[model](Principled(**inputs), v, l)
    got = principled_torch.MODELS[model](torch.from_numpy(v), torch.from_numpy(l),
                                         **{k: torch.from_numpy(x) for k, x in inputs.items()}).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("parameters", [10, 12])  # 12: with a normal map
@pytest.mark.parametrize("model", list(MODELS))
def test_the_fits_texels_by_columns_evaluation_and_jacobian_are_the_models(model, parameters):
    """What the fit evaluates: texels' inputs (B, 1) against columns' directions (1, C), where
    table lookups interpolate the per-texel axes first and the layers' weight stays per texel.
    The values equal the numpy model's at every (texel, column), and the Jacobian the fit takes
    from the model's parts (the Schlick coat's: base and lobe, the coat weight's column exact)
    equals finite differences of the whole model."""
    import torch

    from tvbtf.shading import fit

    rng = np.random.default_rng(8)
    texels, columns = 12, 150
    views = spherical_to_vectors(rng.uniform(0, 80, columns), rng.uniform(0, 360, columns))
    lights = spherical_to_vectors(rng.uniform(0, 80, columns), rng.uniform(0, 360, columns))
    raw = torch.from_numpy(rng.normal(0.0, 1.5, (texels, parameters)))
    v_t, l_t = torch.from_numpy(views), torch.from_numpy(lights)
    got = fit.model(raw, v_t, l_t, model).numpy()
    p = {k: x.numpy() for k, x in fit._inputs(raw).items()}
    inputs = Principled(**{k: x[:, None] for k, x in p.items()})
    np.testing.assert_allclose(got, np.pi * MODELS[model](inputs, views[None], lights[None]), rtol=1e-9, atol=1e-12)

    parts = fit._model_of(model, v_t, l_t)
    whole = fit._Model(model, v_t, l_t)
    data = torch.from_numpy(got * rng.uniform(0.5, 2.0, got.shape))
    eps = torch.full((texels, 1, 1), 1e-3, dtype=torch.float64)
    args = (fit._log_data(data, eps), torch.ones_like(data), eps)
    r, jac = fit._jacobian(parts, raw, parts.parts(raw), *args)
    r_whole, jac_whole = fit._jacobian(whole, raw, whole.parts(raw), *args)
    np.testing.assert_allclose(r.numpy(), r_whole.numpy(), rtol=0, atol=1e-12)
    # finite differences of step 1e-6 against them or an exact column: agree to about 1e-6 of the column's scale
    scale = jac_whole.abs().amax(dim=(0, 1, 2), keepdim=True).clamp_min(1e-12)
    assert ((jac - jac_whole).abs() / scale).max().item() < 1e-5


def test_the_schlick_coat_is_the_base_dimmed_by_the_view_plus_a_schlick_lobe():
    """evaluate_schlick_coat against its definition: Schlick's Fresnel written out here (the
    model's lobe takes it from the F82-tint Fresnel with a white tint), the dimming by the
    view's Fresnel alone, and no coat at weight 0."""
    rng = np.random.default_rng(4)
    n = 300
    v = spherical_to_vectors(rng.uniform(0, 80, n), rng.uniform(0, 360, n))
    l = spherical_to_vectors(rng.uniform(0, 80, n), rng.uniform(0, 360, n))
    w, r = rng.uniform(0.0, 1.0, (n, 1)), rng.uniform(0.1, 0.6, n)
    h = (v + l) / np.linalg.norm(v + l, axis=-1, keepdims=True)
    schlick = lambda c: 0.04 + 0.96 * (1 - c) ** 5  # noqa: E731
    lobe = ggx_reflection(v, l, r[:, None] ** 2, r[:, None] ** 2,
                          lambda c: schlick(c) * np.ones(3))  # white, as a dielectric's
    base = Principled(base_color=rng.uniform(0, 1, (n, 3)), roughness=rng.uniform(0.2, 0.8, n), coat_weight=w[:, 0],
                      coat_roughness=r, metallic=rng.uniform(0, 1, n))
    want = evaluate(Principled(**{**base.__dict__, "coat_weight": 0.0}), v, l) * (1 - w * schlick(v[:, 2:3])) + w * lobe
    np.testing.assert_allclose(evaluate_schlick_coat(base, v, l), want, rtol=1e-12, atol=1e-15)
    off = Principled(**{**base.__dict__, "coat_weight": 0.0})
    np.testing.assert_array_equal(evaluate_schlick_coat(off, v, l), evaluate(off, v, l))
    # and it is not Principled's own coat (exact dielectric Fresnel, albedo-scaled dimming)
    assert np.abs(evaluate_schlick_coat(base, v, l) - evaluate(base, v, l)).max() > 1e-2


def test_the_fit_recovers_the_simulators_bare_steel():
    """At age 0 the rust model is brushed steel, which the Principled BSDF represents exactly
    (metal, Schlick Fresnel = F82 tint with a white tint, anisotropic GGX along x): the fit
    must find it from a random tenth of the full dome's pairs. The starts were chosen on seed 5;
    this is seed 11. Measured: relative RMSE 0.06-0.31 % over seed 5's row of texels."""
    from tvbtf.common.directions import dome_subset
    from tvbtf.shading.fit import fit_principled
    from tvbtf.simulation.materials import make_material
    from tvbtf.simulation.synth import material_btf

    rust = make_material("rust", 8, seed=11, ages=(0.0, 35.0, 70.0), lobes="ggx")  # not the default Beckmann
    full = dome_subset("full")
    btf = material_btf(rust, 0.0, full, full)  # (3, H, W, V, L)
    rng = np.random.default_rng(0)
    cols = rng.choice(len(full) ** 2, 800, replace=False)
    vi, li = cols // len(full), cols % len(full)
    row = btf[:, 2, 2:6][:, :, vi, li].transpose(1, 2, 0)  # four texels
    fit = fit_principled(row, full.vectors[vi], full.vectors[li], iterations=30)
    assert fit.rel_rmse.max() < 0.01, fit.rel_rmse
    state = rust.state(0.0)
    lobe = state.lobes[0]
    at, ab = lobe.alpha_t[2, 2:6], lobe.alpha_b[2, 2:6]
    np.testing.assert_allclose(fit.params["metallic"], 1.0, atol=0.02)
    np.testing.assert_allclose(fit.params["base_color"], lobe.f0[2, 2:6], rtol=0.03)
    np.testing.assert_allclose(fit.params["roughness"], (at * ab) ** 0.25, rtol=0.03)  # alpha = sqrt(at ab)
    np.testing.assert_allclose(fit.params["anisotropic"], (1 - at / ab) / 0.9, atol=0.03)
    np.testing.assert_allclose(fit.params["anisotropic_rotation"], 0.25, atol=0.01)  # brushed along x: wide along y


def test_the_fit_ignores_unmeasured_columns():
    from tvbtf.common.directions import dome_subset
    from tvbtf.shading.fit import fit_principled

    d = dome_subset("tiny")
    rng = np.random.default_rng(3)
    cols = rng.choice(len(d) ** 2, 300, replace=False)
    v, l = d.vectors[cols // len(d)], d.vectors[cols % len(d)]
    truth = Principled(base_color=np.array([[0.6, 0.3, 0.2], [0.1, 0.4, 0.2]])[:, None, :],
                       roughness=np.array([0.35, 0.6])[:, None], coat_weight=np.array([0.0, 0.8])[:, None],
                       coat_roughness=0.2)
    values = np.pi * evaluate(truth, v[None], l[None])
    measured = rng.uniform(size=300) > 0.2
    spoiled = values.copy()
    spoiled[:, ~measured] = rng.uniform(5.0, 50.0, size=spoiled[:, ~measured].shape)  # clipped: garbage
    spoiled[0, np.flatnonzero(~measured)[:5]] = np.nan  # and not even numbers
    fit = fit_principled(spoiled, v, l, measured, iterations=25)
    assert fit.rel_rmse.max() < 1e-3, fit.rel_rmse  # over the measured columns
    refit = Principled(**{k: (x[:, None] if x.ndim == 1 else x[:, None, :]) for k, x in fit.params.items()})
    np.testing.assert_allclose(np.pi * evaluate(refit, v[None], l[None]), values, rtol=0.02, atol=1e-4)


def test_the_schlick_coat_fit_recovers_texels_of_its_own_model():
    """The Schlick-coat model's fit (its Jacobian from the base and the lobe, the coat
    weight's column exact) finds texels made by that model: coated dielectrics of different
    coat weights and roughnesses, and a bare one, from 300 tiny-dome pairs."""
    import torch

    from tvbtf.common.directions import dome_subset
    from tvbtf.format.schema import SCHLICK_COAT_MODEL
    from tvbtf.shading import principled_torch
    from tvbtf.shading.fit import fit_principled

    d = dome_subset("tiny")
    rng = np.random.default_rng(12)
    cols = rng.choice(len(d) ** 2, 300, replace=False)
    v, l = d.vectors[cols // len(d)], d.vectors[cols % len(d)]
    coat_weight, coat_roughness = np.array([0.9, 0.5, 0.0]), np.array([0.25, 0.45, 0.3])
    truth = dict(base_color=np.array([[0.5, 0.2, 0.1], [0.1, 0.3, 0.5], [0.4, 0.4, 0.3]])[:, None, :],
                 roughness=np.array([0.5, 0.7, 0.35])[:, None], coat_weight=coat_weight[:, None],
                 coat_roughness=coat_roughness[:, None])
    values = np.pi * principled_torch.evaluate_schlick_coat(
        torch.from_numpy(v)[None], torch.from_numpy(l)[None],
        **{k: torch.from_numpy(x) for k, x in truth.items()}).numpy()
    fit = fit_principled(values, v, l, model=SCHLICK_COAT_MODEL)
    # measured 3e-10 to 5e-9 relative RMSE and every input to 1e-4 (the model is the data's);
    # a texel in another basin is percents off
    assert fit.rel_rmse.max() < 1e-6, fit.rel_rmse
    np.testing.assert_allclose(fit.params["coat_weight"], coat_weight, atol=1e-3)
    np.testing.assert_allclose(fit.params["coat_roughness"][:2], coat_roughness[:2], atol=1e-3)
    np.testing.assert_allclose(fit.params["roughness"], truth["roughness"][:, 0], atol=1e-3)


def test_the_fit_recovers_a_normal_map_of_its_own_model():
    """With a normal map the Schlick-coat fit finds texels made by that model with tilted
    normals (a glossy metal tilted 12 degrees, a coated dielectric tilted 20, a rough
    dielectric tilted 6) from 600 full-dome pairs, the normal to a fraction of a degree."""
    import torch

    from tvbtf.common.directions import dome_subset
    from tvbtf.format.schema import SCHLICK_COAT_MODEL
    from tvbtf.shading import principled_torch
    from tvbtf.shading.fit import fit_principled

    d = dome_subset("full")
    rng = np.random.default_rng(13)
    cols = rng.choice(len(d) ** 2, 600, replace=False)
    v, l = d.vectors[cols // len(d)], d.vectors[cols % len(d)]
    normal = spherical_to_vectors(np.array([12.0, 20.0, 6.0]), np.array([40.0, 200.0, 300.0]))
    truth = dict(base_color=np.array([[0.8, 0.6, 0.5], [0.1, 0.3, 0.5], [0.4, 0.4, 0.3]])[:, None, :],
                 metallic=np.array([1.0, 0.0, 0.0])[:, None], roughness=np.array([0.35, 0.5, 0.7])[:, None],
                 coat_weight=np.array([0.0, 0.8, 0.0])[:, None], coat_roughness=np.array([0.3, 0.25, 0.3])[:, None],
                 normal=normal[:, None, :])
    values = np.pi * principled_torch.evaluate_schlick_coat(
        torch.from_numpy(v)[None], torch.from_numpy(l)[None],
        **{k: torch.from_numpy(x) for k, x in truth.items()}).numpy()
    fit = fit_principled(values, v, l, model=SCHLICK_COAT_MODEL, normal_map=True)
    assert fit.rel_rmse.max() < 1e-4, fit.rel_rmse
    angle = np.degrees(np.arccos(np.clip(np.sum(fit.params["normal"] * normal, -1), -1, 1)))
    assert angle.max() < 0.2, angle
    flat = fit_principled(values, v, l, model=SCHLICK_COAT_MODEL)  # without: the tilt is the fit's error
    assert flat.rel_rmse.min() > 100 * fit.rel_rmse.max(), (flat.rel_rmse, fit.rel_rmse)


def test_a_normal_map_fit_goes_on_from_the_flat_fits_basin():
    """With --normal-map the fit first finds each texel's basin with the surface's normal and
    then frees the normal from there, so its error on the fitted pairs is never above the flat
    fit's (Levenberg-Marquardt takes only steps that lower it): car paint (flakes tilted by
    about 12 degrees under a coat), 16 texels on 600 full-dome pairs. Seeds 3, 4, 5 measured a
    median loss ratio of 0.28-0.30 and median tilts of 8.5-11 degrees."""
    from tvbtf.common.directions import dome_subset
    from tvbtf.format.schema import SCHLICK_COAT_MODEL
    from tvbtf.shading.fit import fit_principled
    from tvbtf.simulation.materials import make_material, reflectance

    d = dome_subset("full")
    rng = np.random.default_rng(14)
    cols = np.sort(rng.choice(len(d) ** 2, 600, replace=False))
    state = make_material("carpaint", 4, seed=3).state(0.0)
    values = np.stack([reflectance(state, d.vectors[c // len(d)], d.vectors[c % len(d)][None])[0].reshape(-1, 3)
                       for c in cols], 1)  # (16, 600, 3)
    v, l = d.vectors[cols // len(d)], d.vectors[cols % len(d)]
    flat = fit_principled(values, v, l, model=SCHLICK_COAT_MODEL)
    mapped = fit_principled(values, v, l, model=SCHLICK_COAT_MODEL, normal_map=True)
    assert np.all(mapped.loss <= flat.loss * (1 + 1e-12)), (mapped.loss, flat.loss)
    tilt = np.degrees(np.arccos(np.clip(mapped.params["normal"][:, 2], -1, 1)))
    assert np.median(tilt) > 4.0, tilt
    assert np.median(mapped.loss / flat.loss) < 0.5, (mapped.loss, flat.loss)
