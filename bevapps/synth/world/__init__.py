"""A seeded procedural driving world: roads, junctions, parked cars and lane-following traffic.

Everything is in a 2-D world frame on the ground plane, metres, with the axes of the KITTI
camera seen from above: ``x`` to the right, ``z`` forward (the world is the ego camera's
frame at an arbitrary start; the writer re-bases poses on frame 0). Headings are KITTI
``rotation_y`` angles (length axis along ``(cos ry, −sin ry)`` in ``(x, z)``).

* **Roads.** A main road whose centreline is a chain of straight pieces and circular arcs,
  with 1–4 lanes in the ego's direction, 0–4 oncoming lanes, optional parking strips and
  sidewalks on both sides. Straight pieces may carry an X- or T-junction with a cross road
  (one lane each way) at 90° ± jitter.
* **Routes.** Every moving vehicle follows a *route*, a polyline resampled every
  :data:`ROUTE_DS_M`: a main-road lane, a cross road straight through a junction, or a
  right turn (main → cross arm, cross arm → main), built with circular fillets.
* **Traffic.** The Intelligent Driver Model along each route; the leader of a vehicle is
  the nearest vehicle ahead that overlaps its route laterally and heads the same way,
  whatever route it is on (so merges, turns and lane changes need no special cases).
  Signals at junctions alternate main/cross green with an all-red clearance; vehicles stop
  at stop lines when they can. Lane changes on multi-lane roads when the target lane is
  free; desired speeds drift. Vehicles enter at route starts (Poisson arrivals) and leave
  at route ends; a warm-up precedes frame 0 so that traffic is in a steady state.
* **Ego.** A vehicle in the same simulation, in one of the main road's forward lanes; the
  camera sits ``camera_forward_offset_m`` ahead of its centre, ``camera_height_m`` above
  the ground.

:func:`simulate_scene` returns a :class:`SceneTrajectory`: per frame, the boxes of all
vehicles (moving and parked) in the world frame, and the ego camera pose.

Modules: :mod:`~bevapps.synth.world.geometry` (polylines, headings),
:mod:`~bevapps.synth.world.vehicles` (types, sizes), :mod:`~bevapps.synth.world.roads` (the
network) and :mod:`~bevapps.synth.world.traffic` (the simulation).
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
