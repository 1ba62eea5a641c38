"""Renders through the bpy module with the extension's own code, held to ground truth:
a Lambertian package against Blender's Diffuse BSDF (absolute scale of light power, falloff
and colour), and a flat sample against the reference decoder pixel by pixel (Cycles nodes
and OSL). Every render is kept under test-output/ for a person to look at."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tvbtf.format.schema import ANALYTIC_MODELS

ROOT = Path(__file__).resolve().parent.parent
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy (Blender module) not installed")
OUTPUT = ROOT / "test-output"


def tvbtf(*args, timeout=900):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "backend")}
    return subprocess.run([sys.executable, "-m", "tvbtf.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env)


def blender_script(name: str, *args) -> dict:
    """Run tests/blender/NAME with the bpy module and the backend on the path; its RESULT line."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "backend")}
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "blender" / name), *map(str, args)],
                          capture_output=True, text=True, timeout=900, env=env)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    assert lines, proc.stdout[-2000:] + proc.stderr[-3000:]
    return json.loads(lines[-1][7:])


@needs_bpy
@pytest.mark.parametrize("engine", ["cycles", "osl", "eevee"])
def test_fidelity_lambert_and_decoder(engine):
    out = OUTPUT / f"fidelity_{engine}"
    proc = tvbtf("fidelity", "--engine", engine, "--outdir", out, "--json")
    if engine == "eevee" and proc.returncode != 0 and any(k in proc.stderr for k in ("EGL", "GPU", "OpenGL")):
        pytest.skip("EEVEE has no GPU context on this machine: " + proc.stderr.strip().splitlines()[-1])
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    # Cycles 1 %: what remains is the decoder's own barycentric interpolation of cos(theta)
    # over the 151-direction dome (about 0.6 % at 50 degrees), not the renderer's scale.
    # EEVEE 3 %: its Diffuse BSDF reference itself is an approximation (measured 2 %).
    tol = 0.03 if engine == "eevee" else 0.01
    assert report["lambert_rel_err"] < tol, report["lambert"]
    assert abs(report["lambert"]["scale"] - 1) < 0.01, report["lambert"]
    # the shaders do the decoder's arithmetic on float32 tables: far inside 1 % (3 % EEVEE)
    assert report["decoder_rel_rmse"] < tol, report["decoder"]
    assert all(c["pixels"] > 2000 for c in report["decoder"]["cases"])
    # warped interpolation is held as tightly, on cases where it differs visibly from linear
    warped = [c for c in report["decoder"]["cases"] if c["interpolation"] == "warped"]
    assert warped and max(c["warped_vs_linear_rel"] for c in warped) > 0.03, warped
    assert (out / f"lambert_btf_{engine}.png").exists() and (out / f"decoder_{engine}_case0_render.png").exists()
    if engine == "osl":
        # a box between the sample and the sun: trace() darkens exactly the texels whose ray to
        # the sun meets it (measured 0.10 % against decoder x visibility over 290 shadowed and
        # 5,486 lit pixels); a shader without shadows would score shadowless_rel_rmse
        shadow = report["shadow"]
        assert shadow["shadowed_pixels"] > 150 and shadow["lit_pixels"] > 3000, shadow
        assert shadow["shadowless_rel_rmse"] > 0.1, shadow
        assert shadow["shadowed_over_lit"] < 0.01, shadow
        assert report["shadow_rel_rmse"] < 0.01, shadow
    else:
        assert "shadow" not in report
    if engine != "eevee":
        # the numpy Principled BSDF (tvbtf.shading.principled) against Blender's own: within the
        # issue's 1 % everywhere; cases whose sharpest lobe has alpha >= 0.04 measured at most
        # 1.0e-4 (both engines), so 1e-3 there; the coat of roughness 0.1 measured 1.6e-3, which
        # is Cycles' float32 arithmetic (a float32 GGX D alone is 1.1e-3 off the exact one)
        # The three cases with a tilted Normal (a normal map's) are held per view: the view whose
        # mirror direction Cycles raises is the dimmest, and dropping that correction (or the
        # diffuse's bump shadowing) put single views 7-30 % off but the metal's whole case 0.06 %
        # (measured 2026-12-24; with them at most 1.6e-3 per view, the coat of roughness 0.1's)
        principled = report["principled"]
        assert len(principled["cases"]) == 11 and all(c["pixels"] > 5000 for c in principled["cases"])
        assert report["principled_rel_rmse"] < 0.01, principled
        sharp = {"clear coat over paint", "coated plastic, tilted normal"}
        assert all(c["rel_rmse"] < 1e-3 for c in principled["cases"] if c["case"] not in sharp), principled
        assert all(max(c["rel_rmse_per_view"]) < 0.01 for c in principled["cases"]), principled
    else:
        assert "principled" not in report
    if engine != "eevee":
        # the node group's Principled layer and residual against the decoder, seven cases (Detail
        # 0 and Dither 0 among them) per analytic model: measured 2e-7 to 8.6e-5 (SVM) and 6.7e-5
        # to 1.03e-4 (OSL, where the Script node renders the residual beside the group's layer),
        # so 1e-3; the issue asks 1.5 %. (The two models differ by 0.9 % on the package's
        # near-mirror case, so a graph of the wrong one fails.)
        analytic = report["analytic"]
        assert len(analytic["cases"]) == 14 and all(c["pixels"] > 3000 for c in analytic["cases"])
        assert {c["model"] for c in analytic["cases"]} == set(ANALYTIC_MODELS)
        assert report["analytic_rel_rmse"] < 1e-3, analytic
        # Dither on: each pixel (one sample) matches the layer of one of its four texels (on the
        # node path of one of the two steps around its age too, and the residual at one of the
        # 3 x 3 vertices of its angular interpolation), picked with their weights: the picks'
        # z-scores measured within 2.9 (the mean's 2.5), a nearest-texel pick scores 12-31; one
        # candidate matches 48-100 % of the pixels (the near-mirror case the fewest: there the
        # residual's vertices differ by less than 0.3 % of the highlight)
        dithered = [c for c in analytic["cases"] if c["dither"]]
        axes = 2 if engine == "osl" else 3
        assert len(dithered) == 12 and all(c["dither_clear_pixels"] > 0.3 * c["pixels"] for c in dithered), dithered
        assert all(len(c["dither_pick_z"]) >= 3 * axes and max(map(abs, c["dither_pick_z"])) < 5
                   for c in dithered), dithered
        assert all(max(map(abs, c["dither_mean_z"])) < 5 for c in dithered), dithered
        if engine == "osl":
            # the OSL band (docs/blender.md, Known limits), rendered on one thread: 0 of 14 runs
            # had a pixel over 20 x the decoder (2 of 8 at two threads, half the image each)
            assert all(c["osl_band_share"] == 0 for c in analytic["cases"]), analytic["cases"]
    else:
        assert "analytic" not in report
    if engine == "cycles":
        # under bpy's city HDRI, no lamps, against the model's Monte Carlo integral (standard
        # error measured 0.08-0.41 %), rust seeds 9-12 measured (stop 38, the check's seed 9):
        # - as built (Dither 1: each sample one texel's BSDF, picked by its bilinear weight):
        #   0.67-3.09 % bare steel, 2.96-4.94 % at 40 min, against the BTF-only Diffuse world
        #   term's 144-163 % and 19.6-28.5 %: so 7 % and a quarter of the BTF's
        # - each pixel given its texel's maps (Closest), the fitted BSDFs themselves: within
        #   0.04 points of as built on every seed and age, so 0.5 points apart at most
        # - Dither 0 (the texels' inputs blended): 0.74-3.23 % and 8.3-12.9 %, 0.39-0.54 of the
        #   BTF's at 40 min: so 16 % and 0.75 of it
        env = report["environment"]
        assert len(env["cases"]) == 4 and all(c["pixels"] > 2000 for c in env["cases"]), env
        assert all(c["reference_standard_error"] < 0.005 for c in env["cases"]), env
        assert env["white_diffuse_rel_err"] < 0.005, env  # the scene itself: a white Diffuse BSDF
        assert report["env_rel_err"] < 0.07, env
        assert env["layered"]["env_inputs_rel_err"] < 0.16, env
        for layered, btf in zip(*([c for c in env["cases"] if c["package"] == k] for k in ("layered", "btf_only"))):
            assert layered["env_rel_err"] < btf["env_rel_err"] / 4, (layered, btf)
            assert abs(layered["env_rel_err"] - layered["env_closest_rel_err"]) < 0.005, layered
            assert layered["env_inputs_rel_err"] < 0.75 * btf["env_rel_err"], (layered, btf)
    else:
        assert "environment" not in report


@needs_bpy
def test_render_command_frames_between_measured_ages(tmp_path):
    pkg = tmp_path / "rust.tvbtf"
    proc = tvbtf("synth", pkg, "--material", "rust", "--dome", "tiny", "--resolution", "24", "--components", "4")
    assert proc.returncode == 0, proc.stderr
    out = OUTPUT / "render_sphere"
    proc = tvbtf("render", pkg, out, "--scene", "sphere", "--ages", "0,15,70", "--samples", "2",
                 "--resolution", "64x64", "--components", "4", "--interpolation", "both", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report["ages"] == [0.0, 15.0, 70.0] and report["interpolations"] == ["linear", "warped"]
    assert len(report["render_s"]) == 4  # a measured age looks the same in both modes: rendered once
    import cv2
    import numpy as np

    frames = {(a, m): cv2.imread(str(out / f"frame_{a:g}_{m}.png")).astype(float)
              for a in (0, 15, 70) for m in ("linear", "warped")}
    assert all(f.shape == (64, 64, 3) for f in frames.values())
    # the sphere is lit (not black) and the aged frame differs from the fresh one
    assert all(f[20:44, 20:44].mean() > 10 for f in frames.values())
    assert np.abs(frames[70, "linear"] - frames[0, "linear"]).mean() > 3
    assert np.array_equal(frames[0, "linear"], frames[0, "warped"])
    # in between, the warped frame differs from the cross-fade
    assert np.abs(frames[15, "warped"] - frames[15, "linear"]).mean() > 0.5
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet.shape[1] == 3 * 64 and sheet.shape[0] > 2 * 64
    for key in frames:
        assert (out / f"frame_{key[0]:g}_{key[1]}.exr").stat().st_size > 0


@needs_bpy
def test_render_refuses_bad_options(tmp_path, random_zip):
    proc = tvbtf("render", random_zip, tmp_path / "o", "--engine", "povray")
    assert proc.returncode == 2 and "--engine" in proc.stderr and "Traceback" not in proc.stderr
    proc = tvbtf("render", random_zip, tmp_path / "o", "--resolution", "big")
    assert proc.returncode == 2 and "--resolution" in proc.stderr
    proc = tvbtf("render", tmp_path / "missing.tvbtf", tmp_path / "o")
    assert proc.returncode == 2 and "missing.tvbtf" in proc.stderr


@needs_bpy
def test_render_layered_package_on_the_osl_path(tmp_path):
    """A layered package (format version 4) renders on the OSL path too: the Script node gives
    the residual, the node group's Layer output the Principled layer (held to the decoder in
    test_fidelity_lambert_and_decoder[osl])."""
    from tvbtf.render.blender_render import layered_package

    layered = layered_package(tmp_path / "layered.tvbtf")
    out = OUTPUT / "render_layered_osl"
    proc = tvbtf("render", layered, out, "--engine", "osl", "--samples", "1", "--resolution", "32x32",
                 "--ages", "5", "--dither", "0", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout)["dither"] == 0.0
    import cv2

    frames = sorted(out.glob("frame_5*.png"))
    assert frames, list(out.iterdir())
    assert cv2.imread(str(frames[0])).mean() > 5  # lit, not black


@needs_bpy
def test_addon_import_age_keyframes_lights_and_reload(tmp_path, random_zip):
    bad = tmp_path / "broken.tvbtf"
    bad.write_bytes(random_zip.read_bytes()[:2000])
    r = blender_script("addon_behaviour.py", random_zip, bad, tmp_path)
    # the refusal is reported (an ERROR report raises in background mode) and names the file
    assert r["bad"] == ["CANCELLED"] and "broken.tvbtf" in r["bad_message"], r
    assert r["untouched"], r
    # the cost figure bench_render reports is the number of image lookups the group really holds
    assert r["lookups_recorded"] == r["lookups_counted"] > 0, r
    assert r["good"] == ["FINISHED"]
    assert r["age_ui"]["min"] == 0.0 and r["age_ui"]["max"] == 40.0 and "measured" in r["age_ui"]["description"]
    assert r["group_age_range"] == [0.0, 40.0]
    assert abs(r["age_at_frame_6"] - 20.0) < 1e-3  # keys 0 -> 40 at frames 1, 11: midway (symmetric Bezier)
    assert r["update"] == ["FINISHED"] and r["lights_after"] == r["lights_before"] + 1
    assert r["interpolation_imported"] == "WARPED" and r["warped_input_linear"] == 0.0
    assert r["kept_after_update"] == ["LINEAR", 3.0, 0.75]
    assert r["interpolation_after_reload"] == "WARPED"
    assert r["reload_mean"] > 0 and r["reload_max_abs_diff"] < 1e-5
    assert r["update_missing_atlas"] == ["FINISHED"] and "atlas image" in r["missing_atlas_problem"], r


@needs_bpy
def test_layered_package_at_8_components_and_4_lights_renders_between_steps(tmp_path):
    """A layered package of 8 components under four lights, between two steps: not black (the
    SVM stack: one mix of every light's residual rendered it black), and Dither on and off
    agree on the mean (they differ in how the texels blend: 1.8 % apart whole and 3.2 % at
    Detail 0 on these random maps; the renders are deterministic)."""
    r = blender_script("layered_lights.py", OUTPUT / "layered_lights")
    assert r["lights"] == 4, r
    for dither in ("1", "0"):
        whole, layer = r[f"dither{dither}_detail8"], r[f"dither{dither}_detail0"]
        assert whole > 1.05 * layer > 0, r  # the residual's emissions are there
    for detail in ("8", "0"):
        assert abs(r[f"dither1_detail{detail}"] / r[f"dither0_detail{detail}"] - 1) < 0.08, r


@needs_bpy
def test_a_layered_group_saved_before_the_picked_parts_gains_them_on_a_rebuild(tmp_path):
    """A file saved before stop 39 holds layered groups without the residual's picked parts;
    a rebuild (Update Lights after the rig changed) keeps the old channel parts, adds the
    picked ones, and renders exactly as a rebuild of a current group (Cycles, same seed)."""
    r = blender_script("old_layered_group.py", OUTPUT / "old_layered_group")
    assert r["old_part_lists"] == 3 and r["rebuilt_part_lists"] == 6, r
    assert r["interpolating_parts_reused"] and r["picked_parts_new"] and r["old_group_removed"], r
    assert r["mean_from_old"] > 0 and abs(r["mean_from_old"] / r["mean_from_current"] - 1) < 1e-6, r
