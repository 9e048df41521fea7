"""Rerun logging: the one package of the project that imports ``rerun`` (rerun-sdk 0.41).

``rerun`` is imported lazily, inside the functions that need it: ``import bevapps.viz``
imports nothing of Rerun, and with no logging option (:meth:`Recorder.open` with neither
``rrd``, ``spawn`` nor ``serve``) the caller gets a :class:`NullRecorder` whose methods do
nothing. Usage, the entity tree and the timelines are described in docs/rerun.md.

Modules: :mod:`~bevapps.viz.recorder` (the recorders), :mod:`~bevapps.viz.log_methods` (what
:class:`Recorder` logs), :mod:`~bevapps.viz.entities` (entity paths, colours, view
coordinates), :mod:`~bevapps.viz.viewer` (viewer processes and ports),
:mod:`~bevapps.viz.blueprint`, :mod:`~bevapps.viz.options` (the commands' flags) and
:mod:`~bevapps.viz.rrd` (reading recordings back). The logging benchmark is
:func:`bevapps.bench.bench_logging`.
"""

from bevapps.viz.blueprint import default_blueprint
from bevapps.viz.entities import ENTITY_PATHS, TIMELINES, to_view, track_colours
from bevapps.viz.options import add_viz_args
from bevapps.viz.recorder import NullRecorder, Recorder
from bevapps.viz.rrd import EntitySummary, RrdSummary, format_summary, read_component, summarise_rrd
from bevapps.viz.viewer import LOCALHOST, ServePlan, has_display, plan_serve, rerun_binary

__all__ = [
    "ENTITY_PATHS",
    "LOCALHOST",
    "TIMELINES",
    "EntitySummary",
    "NullRecorder",
    "Recorder",
    "RrdSummary",
    "ServePlan",
    "add_viz_args",
    "default_blueprint",
    "format_summary",
    "has_display",
    "plan_serve",
    "read_component",
    "rerun_binary",
    "summarise_rrd",
    "to_view",
    "track_colours",
]
