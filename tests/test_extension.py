"""The Blender extension: manifest validated by Blender's own validator, zip built, installed
in the bpy module, reading packages with an exact copy of the backend's format code."""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy (Blender module) not installed")


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ext")
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Success parsing TOML" in proc.stderr
    return Path(proc.stdout.strip().splitlines()[-1])


@needs_bpy
def test_zip_holds_the_addon_and_an_exact_copy_of_the_format_code(extension_zip):
    with zipfile.ZipFile(extension_zip) as zf:
        names = set(zf.namelist())
        assert {"blender_manifest.toml", "__init__.py", "operators/validate_package.py"} <= names
        for src in (ROOT / "backend" / "tvbtf" / "format").glob("*.py"):
            assert zf.read(f"tvbtf_format/{src.name}") == src.read_bytes(), src.name
        assert not [n for n in names if "__pycache__" in n]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    mods = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            mods.add(node.module.split(".")[0])
    return mods


def test_addon_and_format_code_use_only_bpy_mathutils_numpy_and_the_stdlib():
    allowed = set(sys.stdlib_module_names) | {"bpy", "bpy_extras", "mathutils", "numpy", "addon_utils", "__future__"}
    files = [*(ROOT / "blender_addon").rglob("*.py"), *(ROOT / "backend" / "tvbtf" / "format").glob("*.py")]
    assert files
    for f in files:
        bad = _imports(f) - allowed
        assert not bad, f"{f.relative_to(ROOT)} imports {bad}"


@needs_bpy
def test_extension_installs_in_blender_and_validates_packages(extension_zip, random_zip, tmp_path):
    bad = tmp_path / "bad.tvbtf"
    bad.write_bytes(random_zip.read_bytes()[:3000])
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "blender" / "validate_operator.py"),
                           str(extension_zip), str(random_zip), str(bad)], capture_output=True, text=True, timeout=300)
    results = [l for l in proc.stdout.splitlines() if l.startswith("RESULT")]
    assert "RESULT install ['FINISHED']" in results, proc.stdout + proc.stderr
    assert "RESULT good ['FINISHED']" in results, proc.stdout + proc.stderr
    refused = [r for r in results if r.startswith("RESULT bad refused")]
    assert refused and "bad.tvbtf" in refused[0] and "not a valid .tvbtf zip" in refused[0], results
