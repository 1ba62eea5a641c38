"""Stage, validate and zip the Blender extension.

The extension is blender_addon/ plus shader_nodes/ plus an exact copy of the backend's
pure-Python package reader (backend/tvbtf/format -> tvbtf_format/), so Blender reads
packages by the same rules as the backend without torch, OpenCV or OpenEXR.

    python tools/build_extension.py [--out build/extension]   -> prints the zip's path
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ADDON = ROOT / "blender_addon"
SHADERS = ROOT / "shader_nodes"
FORMAT = ROOT / "backend" / "tvbtf" / "format"


def blender_ext_cli() -> Path:
    """The extension validator/builder that ships inside the bpy wheel."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        sys.exit("build_extension: the bpy module is not installed (pip install bpy==5.0.1)")
    base = Path(next(iter(spec.submodule_search_locations)))
    found = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        sys.exit(f"build_extension: blender_ext.py not found under {base}")
    return found[-1]


def stage(out: Path) -> Path:
    staging = out / "tvbtf"
    if staging.exists():
        shutil.rmtree(staging)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".*")
    shutil.copytree(ADDON, staging, ignore=ignore)
    if SHADERS.is_dir():
        shutil.copytree(SHADERS, staging / "shader_nodes", ignore=ignore)
    shutil.copytree(FORMAT, staging / "tvbtf_format", ignore=ignore)
    return staging


def run(args: list[str]) -> None:
    proc = subprocess.run([sys.executable, str(blender_ext_cli()), *args], capture_output=True, text=True)
    sys.stderr.write(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        sys.exit(f"build_extension: blender_ext {args[0]} failed ({proc.returncode})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "extension")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    staging = stage(args.out)
    run(["validate", str(staging)])
    zip_path = args.out / "tvbtf-extension.zip"
    zip_path.unlink(missing_ok=True)
    run(["build", "--source-dir", str(staging), "--output-filepath", str(zip_path)])
    run(["validate", str(zip_path)])
    print(zip_path)


if __name__ == "__main__":
    main()
