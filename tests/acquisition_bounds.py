"""The accuracy every simulated tiny dome of the test fixtures' configuration (16 texels, one
step, the simulator's effects on) is held to, against its ground truth: each bound is the worst
of seeds 0-19 plus the spread (worst - best), measured by bench/bench_error_budget.py --effects
--groups all (docs/calibration-format.md, "The effects the pipeline does not share"). The
ranges measured over the 20 seeds:
  focal 0.19-0.47 %, principal point 6.3-9.9 px (the drift between zoom steps, not
  calibrated), rotation 0.25-0.39 deg, camera position 1.3-3.0 mm, flash position 3.0-4.4 mm,
  Lambertian on the sample 0.58-1.41 % worst and 0.18-0.87 % median, bare factors 1.2-3.1 %
  worst (they carry each flash's distance error and the targets' albedo errors); marker
  corners 0.042-0.103 px. Rectified, since the gradient-corrected demosaicing (2026-12-20):
  PSNR 36.5-38.0 dB, rel_err 1.09-1.41 % (with bilinear demosaicing: 34.7-36.9 dB, 1.23-1.50 %).
"""

CALIBRATION = {
    "focal_rel_err_max": 0.0075,
    "principal_point_err_px_max": 13.6,
    "rotation_err_deg_max": 0.53,
    "position_err_mm_max": 4.7,
    "flash_position_err_mm_max": 5.9,
    "radiometric_rel_err_max": 0.0225,
    "radiometric_rel_err_median": 0.0157,
    "radiometric_factor_rel_err_max": 0.05,
}
RECTIFIED_PSNR_DB_MIN = 34.9
RECTIFIED = {"rel_err_median": 0.0172, "marker_err_px_max": 0.164}


def calibration_outside(figures: dict) -> dict:
    """The calibration figures (calibration_vs_truth) that miss their bound."""
    return {k: figures[k] for k, bound in CALIBRATION.items() if not figures[k] < bound}


def rectified_outside(figures: dict) -> dict:
    """The rectified figures (rectified_vs_truth) that miss their bound."""
    out = {k: figures[k] for k, bound in RECTIFIED.items() if not figures[k] < bound}
    if not figures["psnr_db_median"] >= RECTIFIED_PSNR_DB_MIN:
        out["psnr_db_median"] = figures["psnr_db_median"]
    return out
