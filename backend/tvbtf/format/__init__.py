"""The TV-BTF package format: manifest schema, container access and interpolation.

Everything under `tvbtf.format` uses only the standard library and numpy, so the
Blender extension ships an exact copy of it (see tools/build_extension.py) and
reads packages by the same rules as the backend. Image decoding (OpenEXR) lives
outside, in `tvbtf.common.images`, because Blender loads images itself.
"""
