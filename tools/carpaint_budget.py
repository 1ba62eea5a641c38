"""Where car paint's error at unmeasured directions comes from (issue 19's far <= 5 % target).

The car paint model has three parts the per-texel Principled BSDF must express: a clear coat
(GGX, alpha 0.06, Schlick Fresnel at F0 0.04, which dims what lies below by
(1 - F(view))(1 - F(light))), metallic flakes (one GGX lobe per texel, its normal tilted by about
12 degrees) and a dark green diffuse base. This tool runs tools/principled_novel.py's measurement
(lossless full dome, the fit on 1,500 dome pairs, 200 random unmeasured pairs) on the model and
on the model with one part changed, so that each part's share of the error is seen:

- model: as simulated;
- flat_flakes: every flake's normal is the surface's (what a normal map could give at best; a
  Principled BSDF's Normal input would tilt the diffuse base as well);
- no_flakes: the flakes removed (coat over diffuse);
- no_coat: the coat removed (flakes over diffuse);
- no_flakes_no_coat: the diffuse base alone (a control: the fit's model holds it exactly).

    python tools/carpaint_budget.py [--seeds 6,7,8] [--steps 0,2] [--variants ...] [--json]

Each row also gives the share of the analytic layer's squared error at pairs whose half vector is
within 6 degrees of the normal, where the coat's peak lies.

--coat swaps the fit's coat (in the fit and in the evaluation of what it fitted) to see whether a
coat with the simulator's Fresnel would do better:
- principled: Principled's own coat (exact dielectric Fresnel, dims the base by one minus its
  albedo toward the viewer): what a package fits;
- schlick_add: Coat Weight times a second, metallic Principled BSDF of base colour 0.04 and
  white Specular Tint (its F82-tint Fresnel is then Schlick's at F0 0.04, the simulator's coat
  lobe exactly), added to the first one with its coat off; nothing is dimmed. A node graph can
  render it (an Add Shader of two BSDFs);
- schlick_view: the same, the base dimmed by 1 - w F(view) (F Schlick's of the normal's cosine):
  renderable too (Layer Weight and math nodes);
- schlick_exact: the same, the base dimmed as the simulator dims it, by
  w (1 - F(view)) (1 - F(light)) + 1 - w. Not renderable as a BSDF node graph (it depends on
  each light's direction): the upper bound of the three.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from principled_novel import measure  # noqa: E402
from tvbtf.format.schema import ANALYTIC_MODEL  # noqa: E402
from tvbtf.simulation.materials import LOBE_SHAPES, SurfaceState, _schlick, make_material, material_ages  # noqa: E402

VARIANTS = ("model", "flat_flakes", "no_flakes", "no_coat", "no_flakes_no_coat")
COATS = ("principled", "schlick_add", "schlick_view", "schlick_exact")
COAT_F0 = SurfaceState.coat_f0  # the simulator's coat (0.04)


def _dimming(coat: str, w, view_z, light_z, schlick):
    """What the base keeps under a coat of weight w."""
    if coat == "schlick_view":
        return 1 - w * schlick(view_z)
    if coat == "schlick_exact":
        return w * (1 - schlick(view_z)) * (1 - schlick(light_z)) + 1 - w
    return 1.0


@contextmanager
def swapped_coat(coat: str):
    """principled_novel's numpy evaluation and the fit's torch model with the coat swapped (see
    --coat); restored on leaving."""
    import principled_novel
    from tvbtf.shading import principled as ref
    from tvbtf.shading import principled_torch as pt  # the fit's model calls pt.evaluate

    if coat == "principled":
        yield
        return
    evaluate_np, evaluate_torch = principled_novel.evaluate, pt.evaluate

    def numpy_layer(p, view, light):
        a = p.arrays()
        shape = np.broadcast_shapes(np.shape(view)[:-1], np.shape(light)[:-1], *(x.shape[:-1] for x in a.values()))
        view, light = np.broadcast_to(view, shape + (3,)), np.broadcast_to(light, shape + (3,))
        w = np.clip(a["coat_weight"], 0, None)
        ca = np.clip(a["coat_roughness"], 0, 1) ** 2
        lobe = ref.ggx_reflection(view, light, ca, ca, lambda c: ref.fresnel_f82_tint(c, np.full(3, COAT_F0), np.ones(3)))
        base = ref.evaluate(replace(p, coat_weight=0.0), view, light)
        return base * _dimming(coat, w, view[..., 2:3], light[..., 2:3], lambda c: _schlick(COAT_F0, c)) + w * lobe

    def torch_layer(view, light, base_color, coat_weight, coat_roughness, **inputs):
        as_t = lambda x: torch.as_tensor(x, dtype=view.dtype, device=view.device)  # noqa: E731
        w, r = as_t(coat_weight)[..., None].clamp_min(0), as_t(coat_roughness)[..., None].clamp(0, 1)
        lobe = pt.ggx_reflection(view, light, r ** 2, r ** 2, lambda c: pt.fresnel_f82_tint(
            c, as_t([COAT_F0] * 3), as_t([1.0] * 3)))
        base = evaluate_torch(view, light, base_color, coat_weight=0.0, **inputs)
        schlick = lambda c: COAT_F0 + (1 - COAT_F0) * (1 - c.clamp(0, 1)) ** 5  # noqa: E731
        return base * _dimming(coat, w, view[..., 2:3], light[..., 2:3], schlick) + w * lobe

    # the fit (tvbtf.shading.fit.model) takes its model from pt.MODELS by the manifest's name
    principled_novel.evaluate, pt.evaluate, pt.MODELS[ANALYTIC_MODEL] = numpy_layer, torch_layer, torch_layer
    try:
        yield
    finally:
        principled_novel.evaluate, pt.evaluate, pt.MODELS[ANALYTIC_MODEL] = evaluate_np, evaluate_torch, evaluate_torch


class AlteredCarPaint:
    """A car paint model with one of its parts changed (VARIANTS); the Material interface that
    principled_novel.measure and material_btf use. flat_flakes flattens `base`'s own flake
    normals (its state() reads them), so pass a model made for this wrapper."""

    def __init__(self, base, variant: str):
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r} (one of {', '.join(VARIANTS)})")
        self._base, self.variant = base, variant
        if variant == "flat_flakes":
            flat = np.zeros_like(base.flake_normal)
            flat[..., 2] = 1.0
            base.flake_normal = flat

    def __getattr__(self, name):
        return getattr(self._base, name)

    def state(self, age):
        s = self._base.state(age)
        if self.variant in ("no_flakes", "no_flakes_no_coat"):
            s.lobes[0].weight[:] = 0.0
        if self.variant in ("no_coat", "no_flakes_no_coat"):
            s.coat_weight = None
        return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="6,7,8")
    ap.add_argument("--steps", default="0,2", help="of the material's three default steps (0, 50, 100 washes)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--coat", default="principled", choices=COATS, help="the fit's coat (see above)")
    ap.add_argument("--lobes", default=None, choices=LOBE_SHAPES, help="the flakes' (default beckmann, the "
                                                                       "simulator's; stop 34's budget was ggx)")
    ap.add_argument("--resolution", type=int, default=8)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    unknown = [v for v in args.variants.split(",") if v not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {', '.join(unknown)} (one of {', '.join(VARIANTS)})")
    ages = material_ages("carpaint", 3)
    rows = []
    for seed in map(int, args.seeds.split(",")):
        for step in map(int, args.steps.split(",")):
            for variant in args.variants.split(","):
                model = AlteredCarPaint(make_material("carpaint", args.resolution, seed=seed, ages=ages,
                                                      lobes=args.lobes), variant)
                with swapped_coat(args.coat):
                    r = {"seed": seed, "variant": variant, "coat": args.coat,
                         **measure(model, ages[step], args.resolution, seed)}
                rows.append(r)
                if not args.json:
                    print(f"seed {seed} {ages[step]:5g} washes {variant:18s} {args.coat} coat, residual {100 * r['residual_energy_share']:5.2f} %  "
                          + "  ".join(f"{k} {100 * r[k]['rel_rmse']:5.1f} / {100 * r[k]['far_rel_rmse']:5.1f} %"
                                      for k in ("btf_only", "analytic", "analytic_plus_residual"))
                          + f"  analytic error near the peak {100 * r['analytic_error_near_peak']['share_of_squared_error']:3.0f} %",
                          flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
