"""Synthetic driving scenes: procedural roads and traffic, pinhole renders, KITTI-format writers.

* :mod:`bevapps.synth.world`: road networks, routes and traffic kinematics (10 Hz).
* :mod:`bevapps.synth.camera`: KITTI's camera (P2, image size), projection and near clipping.
* :mod:`bevapps.synth.render`: the OpenCV renderer of a scene's frames.
* :mod:`bevapps.synth.writer`: the dataset writer behind ``bevapps synth``.
* :mod:`bevapps.synth.stats`: traffic statistics for realism checks against real KITTI.
"""

from bevapps.synth.config import OutputConfig, RenderConfig, SynthConfig, WorldConfig, load_synth_config

__all__ = ["OutputConfig", "RenderConfig", "SynthConfig", "WorldConfig", "load_synth_config"]
