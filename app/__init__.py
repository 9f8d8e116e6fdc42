"""NJF Viewer's interactive window: Polyscope + Dear ImGui over :mod:`njf`.

Modules, by what they hold:

* :mod:`app.scene`: what is open (mesh, model, handles or pose parameters), :func:`~app.scene.open_scene`;
* :mod:`app.state`: the interaction state in plain Python (handles, poses, selection, undo,
  overlays, ground truth), drivable by tests without a window;
* :mod:`app.worker`: background threads that run only the newest request;
* :mod:`app.groundtruth`: converged libigl ARAP on demand, in a child process;
* :mod:`app.overlays`: per-face and per-vertex diagnostics (numbers from :mod:`njf.metrics`);
* :mod:`app.camera`: screen-space picking and dragging math;
* :mod:`app.stats`: rolling stage timings;
* :mod:`app.options`: the viewer's typed settings;
* :mod:`app.viewer`: the polyscope window (the only module that imports polyscope);
* :mod:`app.cli`: the ``view`` command.
"""
