"""The extension in real artists' workflows (issue 20): each numbered defect of the issue has
a check here that failed before and passes now, run with the bpy module in fresh scenes
(tests/blender/artist_workflows.py). Renders are Cycles at 1 sample with a fixed seed, so
"renders as before" is held to float rounding (a few ulp of the 0.06 mean), not to noise."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tests" / "blender" / "artist_workflows.py"
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy (Blender module) not installed")
SAME = 1e-6  # Cycles, same scene, same seed: identical up to float rounding


def run_script(*args, home: Path | None = None, timeout=900):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "backend")}
    if home is not None:  # a fresh user folder: no installed extensions, no caches
        home.mkdir(parents=True, exist_ok=True)
        env["HOME"] = str(home)
        for key in ("BLENDER_USER_RESOURCES", "BLENDER_USER_CONFIG", "BLENDER_USER_SCRIPTS",
                    "BLENDER_USER_EXTENSIONS", "XDG_CONFIG_HOME"):
            env.pop(key, None)
    proc = subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(lines[-1][7:]), proc.stdout


@pytest.fixture(scope="module")
def workflows(tmp_path_factory, random_zip):
    from tvbtf.package.io import write_package
    from tvbtf.simulation.synth import random_content

    work = tmp_path_factory.mktemp("workflows")
    same_name = write_package(work / "same-name.tvbtf", random_content(seed=7))  # also "random-test"
    return run_script("scenarios", random_zip, same_name, work)


@needs_bpy
def test_1_two_imports_are_independent(workflows):
    r, _ = workflows
    assert r["names"] == ["random-test", "random-test.001", "random-test.002"]
    assert r["groups_distinct"] and r["atlases_distinct"] and r["first_group_intact"], r
    assert r["first_after_more_imports"] < SAME
    assert r["after_reload_intact"] and r["after_reload_atlases"] and r["after_reload_render"] < SAME, r


@needs_bpy
def test_2_9_atlas_is_packed_compact_and_leaves_no_files(workflows):
    r, _ = workflows
    assert all(r["packed"]) and r["user_files_added"] == [], r
    # fitted width and ZIP compression: 12 x 10 texels of random factors, 5 components;
    # the atlas was 20.6 MB for a 243 KB package before (width 2048, uncompressed float32)
    assert r["atlas_size"][0] < 2048
    assert r["atlas_bytes"] < 2 * r["package_bytes"], r  # measured 1.37x here, 1.03-1.45x on synth packages


@needs_bpy
def test_4_a_second_material_keeps_the_first_ones_lights(workflows):
    r, _ = workflows
    assert r["three_light_slots"] == 3 and r["first_material_group_intact"]
    assert r["after_second_material"] < SAME


@needs_bpy
def test_5_the_rig_follows_the_scene(workflows):
    r, _ = workflows
    assert r["assigned_later"] < SAME  # given the material after import: lit once, as on import
    assert r["renamed_light"] < SAME and r["renamed_rig"] == ["Key renamed"]
    # deleting the fill light renders exactly the key-only scene (and the fill did count)
    assert r["fill_changed_render"] > 0.01 and r["deleted_light"] < SAME
    assert r["deleted_light_slots"] == 1 and len(r["helpers_after_delete"]) == 2
    # a 2 W/m^2 sun outranks a 100 W point light that gives 0.47 W/m^2; then the other way round
    assert r["ranked_rig"] == ["Sun"] and r["reranked_rig"] == ["Key"]
    # moved by a script and updated at once (tvbtf.update_lights), before any depsgraph
    # evaluation: ranked where it is now, not where it was
    assert r["scripted_move_rig"] == ["Sun"], r["scripted_move_rig"]


@needs_bpy
def test_6_the_artists_light_linking_is_kept_and_reported(workflows):
    r, _ = workflows
    assert r["artist_linking_kept"] and r["conflicts"] == ["Key"]


@needs_bpy
def test_7_append_brings_no_foreign_lights_or_objects(workflows):
    r, _ = workflows
    assert r["appended_render"] < SAME  # lit by this file's light, like an import here
    assert r["appended_objects"] == [] and r["appended_orphans"] == [], r
    assert r["appended_lights"] == ["Key"], r
    assert len(r["appended_collections"]) == 2, r  # this scene's rig and its receivers


@needs_bpy
def test_8_mapping_vector_real_world_size_and_meshes_without_uvs(workflows):
    r, stdout = workflows
    assert r["vector_linked"]
    assert abs(r["tiles_per_uv"] / r["tiles_expected"] - 1) < 1e-6
    # real-world size renders as UVs scaled by hand (float rounding at texel edges only)
    assert r["real_world_vs_scaled_uvs"] < 1e-3 and r["real_world_vs_one_tile"] > 0.01, r
    block = stdout.split("NO-UV-IMPORT-BEGIN")[1].split("NO-UV-IMPORT-END")[0]
    assert "No UVs: no UV map" in block, block[-2000:]


@needs_bpy
def test_10_everyday_ux(workflows):
    r, _ = workflows
    assert r["drop_invoke"] == ["FINISHED"] and r["drop_imported"] == 1, r
    assert r["multi_import"] == [["FINISHED"], 2]
    assert np.allclose(r["diffuse_color"][:3], r["mean_albedo"]) and r["diffuse_color"][:3] != [0.8, 0.8, 0.8]
    assert r["is_asset"] and r["preview_size"] == [128, 128] and r["preview_lit_share"] > 0.5
    assert r["step_result"] == ["FINISHED"] and r["age_after_step"] == r["last_age"]
    assert r["progress"] == sorted(r["progress"]) and r["progress"][-1] >= 0.9


@needs_bpy
def test_3_osl_import_turns_osl_on_and_reads_a_real_file(workflows):
    r, _ = workflows
    assert r["osl_enabled"] and r["osl_atlas_exists"]


def test_manifest_has_no_placeholder_links():
    text = (ROOT / "blender_addon" / "blender_manifest.toml").read_text()
    assert "example.invalid" not in text and "example.com" not in text


@needs_bpy
@pytest.mark.parametrize("kind", ["btf", "layered"])
def test_a_saved_file_renders_the_same_on_another_machine(tmp_path, random_zip, kind):
    """Import into an unsaved file, render, save; move the .blend alone to another folder,
    delete everything else (the user folder too), open it in a fresh process with a fresh
    user folder: without the extension (node path) and with it (OSL path, whose cache file
    must come back from the packed atlas). Also a layered package (format version 4), whose
    OSL material adds the node group's Principled layer to the Script node's residual."""
    if kind == "layered":
        from tvbtf.render.blender_render import layered_package

        package = layered_package(tmp_path / "layered.tvbtf")
    else:
        package = random_zip
    here = tmp_path / "here"
    here.mkdir()
    before, _ = run_script("save-for-another-machine", package, here, home=tmp_path / "home-here")
    there = tmp_path / "there"
    there.mkdir()
    for name in ("nodes.blend", "osl.blend"):
        shutil.copy(here / name, there / name)
    pixels = {k: np.load(here / f"here_{k}.npy") for k in ("NODES", "OSL")}
    shutil.rmtree(here)
    shutil.rmtree(tmp_path / "home-here")
    plain, _ = run_script("render-blend", there / "nodes.blend", there / "nodes.npy", home=tmp_path / "home-a")
    assert not any("tvbtf" in a for a in plain["addons"]), plain
    assert np.abs(np.load(there / "nodes.npy") - pixels["NODES"]).max() < SAME
    osl, _ = run_script("render-blend", there / "osl.blend", there / "osl.npy", "--with-extension",
                        home=tmp_path / "home-b")
    assert any("tvbtf" in a for a in osl["addons"]), osl
    assert np.abs(np.load(there / "osl.npy") - pixels["OSL"]).max() < SAME
    assert pixels["OSL"].mean() > 0.01
