"""A seeded procedural driving world: roads, junctions, parked cars and lane-following traffic.

Everything is in a 2-D world frame on the ground plane, metres, with the axes of the KITTI
camera seen from above: ``x`` to the right, ``z`` forward (the world is the ego camera's frame
at an arbitrary start; the writer re-bases poses on frame 0). Headings are KITTI ``rotation_y``
angles (length axis along ``(cos ry, −sin ry)`` in ``(x, z)``). What the roads, routes, traffic
and ego are is described in docs/synthetic.md ("The world").

:func:`simulate_scene` returns a :class:`SceneTrajectory`: per frame, the boxes of all vehicles
(moving and parked) in the world frame, and the ego camera pose. Modules:
:mod:`~bevapps.synth.world.geometry` (polylines, headings), :mod:`~bevapps.synth.world.vehicles`
(types, sizes), :mod:`~bevapps.synth.world.roads` (the network) and
:mod:`~bevapps.synth.world.traffic` (the simulation).
"""

from bevapps.synth.world.geometry import ROUTE_DS_M, heading_to_rotation_y, resample_polyline
from bevapps.synth.world.roads import Junction, RoadNetwork, Route, build_road_network
from bevapps.synth.world.traffic import DT_S, SceneTrajectory, simulate_scene
from bevapps.synth.world.vehicles import TYPE_NAMES

__all__ = [
    "DT_S",
    "ROUTE_DS_M",
    "TYPE_NAMES",
    "Junction",
    "RoadNetwork",
    "Route",
    "SceneTrajectory",
    "build_road_network",
    "heading_to_rotation_y",
    "resample_polyline",
    "simulate_scene",
]
