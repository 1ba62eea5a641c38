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
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from principled_novel import measure  # noqa: E402
from tvbtf.simulation.materials import make_material, material_ages  # noqa: E402

VARIANTS = ("model", "flat_flakes", "no_flakes", "no_coat", "no_flakes_no_coat")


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
                model = AlteredCarPaint(make_material("carpaint", args.resolution, seed=seed, ages=ages), variant)
                r = {"seed": seed, "variant": variant, **measure(model, ages[step], args.resolution, seed)}
                rows.append(r)
                if not args.json:
                    print(f"seed {seed} {ages[step]:5g} washes {variant:18s} residual {100 * r['residual_energy_share']:5.2f} %  "
                          + "  ".join(f"{k} {100 * r[k]['rel_rmse']:5.1f} / {100 * r[k]['far_rel_rmse']:5.1f} %"
                                      for k in ("btf_only", "analytic", "analytic_plus_residual"))
                          + f"  analytic error near the peak {100 * r['analytic_error_near_peak']['share_of_squared_error']:3.0f} %",
                          flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
