"""Rendering packages with Blender as a module (bpy): headless renders and fidelity checks
(blender_render). Only this package needs bpy."""
