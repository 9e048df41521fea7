"""The viewer layout of every recording, built in one place."""

from __future__ import annotations

from bevapps.viz.entities import LOG, METRICS
from bevapps.viz.viewer import import_rerun
from layout.grid import BevGrid

__all__ = ["default_blueprint"]


def default_blueprint(grid: BevGrid | None = None):
    """The default layout of the viewer.

    The BEV view (layout, detections, tracks, forecasts, truth; not the camera) on the left;
    the camera view, the metrics time series and the text log stacked on the right; the time
    panel on the ``frame`` timeline.

    Args:
        grid: the BEV grid; its size in cells sets the BEV view's bounds. Default ``BevGrid()``.

    Returns:
        An ``rerun.blueprint.Blueprint``.

    Raises:
        BevappsError: the Rerun SDK is not installed.
    """
    import_rerun("default_blueprint")
    import rerun.blueprint as rrb

    grid = grid or BevGrid()
    bev = rrb.Spatial2DView(
        name="BEV",
        origin="world",
        contents=["+ $origin/**", "- $origin/camera/**"],
        visual_bounds=rrb.VisualBounds2D(x_range=[0.0, float(grid.size)], y_range=[0.0, float(grid.size)]),
        background=[20, 20, 24],
    )
    right = rrb.Vertical(
        rrb.Spatial2DView(name="Camera", origin="world/camera"),
        rrb.TimeSeriesView(name="Metrics", origin=METRICS),
        rrb.TextLogView(name="Log", origin=LOG),
        row_shares=[2, 2, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(bev, right, column_shares=[3, 2]), rrb.TimePanel(timeline="frame"),
                         collapse_panels=False)
