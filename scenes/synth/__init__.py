"""Procedural changing indoor scenes with exact RGB-D ground truth (`reloc synth`).

textures -> primitives -> objects -> rooms (shell + layout) -> configurations (changes,
lighting, flat mesh arrays) -> trajectories (handheld paths) -> renderer (shading, sensor
noise) -> writer (RIO10-like files); sample writes scenes/sample/, bench times the renderer.
"""
