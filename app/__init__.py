"""The Polyscope + Dear ImGui viewer, a thin layer over :mod:`njf` (being built: see the viewer issue).

Interaction state (handles, poses, selection, settings) lives in plain Python here so tests
can drive it without a window; polyscope calls stay on the main thread.
"""
