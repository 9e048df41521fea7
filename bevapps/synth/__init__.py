"""Synthetic driving scenes: procedural roads and traffic, pinhole renders, KITTI-format writers.

* :mod:`bevapps.synth.world`: road networks, routes and traffic kinematics (10 Hz).
* :mod:`bevapps.synth.render`: OpenCV pinhole renderer with KITTI's P2 and image size.
* :mod:`bevapps.synth.writer`: the dataset writer behind ``bevapps synth``.
* :mod:`bevapps.synth.stats`: traffic statistics for realism checks against real KITTI.
"""

from bevapps.synth.config import OutputConfig, RenderConfig, SynthConfig, WorldConfig, load_synth_config

__all__ = ["OutputConfig", "RenderConfig", "SynthConfig", "WorldConfig", "load_synth_config"]
