"""Default layouts: everything that matters for one item at once, nothing to arrange by hand."""

from __future__ import annotations

import rerun.blueprint as rrb

from viewer.sink import SAMPLE, TIME

__all__ = ["episode_blueprint", "session_blueprint", "shard_blueprint"]


def episode_blueprint(sides: list[str], labels: bool) -> rrb.Blueprint:
    """Cameras side by side (left first, as a person holds them) over 3D, plots and logs."""
    cams = [
        rrb.Spatial2DView(origin=f"world/{s}_camera", contents="$origin/**", name=f"{s} camera")
        for s in sorted(sides, key=lambda s: s != "left")
    ]
    plots = rrb.Vertical(
        rrb.TimeSeriesView(origin="plots/gripper", name="gripper width (m)"),
        rrb.TimeSeriesView(origin="plots/validity", name="validity (1 = valid / flagged)"),
        rrb.TimeSeriesView(origin="plots/tracking", name="tracking quality (ms, mm)"),
    )
    texts: list[rrb.View | rrb.Container] = [rrb.TextLogView(origin="log", name="log")]
    if labels:
        texts.insert(0, rrb.TextDocumentView(origin="labels/current_step", name="current step"))
    texts.append(
        rrb.Tabs(
            rrb.TextDocumentView(origin="episode/info", name="episode"),
            rrb.TextDocumentView(origin="episode/qc", name="QC"),
        )
    )
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*cams),
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="3D (world)"), plots, column_shares=[3, 2]
            ),
            rrb.Horizontal(*texts),
            row_shares=[3, 4, 2],
        ),
        rrb.TimePanel(timeline=TIME),
        collapse_panels=True,
    )


def session_blueprint(cameras: list[str]) -> rrb.Blueprint:
    """Raw session: the videos, the tracker samples in OpenVR space, per-stream health plots."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                *[rrb.Spatial2DView(origin=f"cameras/{c}", name=c) for c in sorted(cameras)]
            ),
            rrb.Horizontal(
                rrb.Spatial3DView(origin="openvr", name="trackers (OpenVR universe)"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="plots/cameras", name="camera frames"),
                    rrb.TimeSeriesView(origin="plots/trackers", name="tracker samples"),
                    rrb.TimeSeriesView(origin="plots/gripper", name="encoder width (m)"),
                ),
                column_shares=[3, 2],
            ),
            rrb.Horizontal(
                rrb.TextLogView(origin="log", name="log"),
                rrb.TextDocumentView(origin="session", name="session"),
            ),
            row_shares=[3, 4, 2],
        ),
        rrb.TimePanel(timeline=TIME),
        collapse_panels=True,
    )


def shard_blueprint(arms: list[str]) -> rrb.Blueprint:
    """Shards: the sample image, each arm's action chunk in its current TCP frame, the sample."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(origin="sample/image", name="image (left | right)"),
                rrb.TextDocumentView(origin="sample/info", name="sample"),
                column_shares=[3, 1],
            ),
            rrb.Horizontal(
                *[
                    rrb.Spatial3DView(origin=f"action/{a}", name=f"{a} action chunk (TCP frame)")
                    for a in arms
                ],
                rrb.TimeSeriesView(origin="plots", name="chunk / token error"),
            ),
            row_shares=[3, 3],
        ),
        rrb.TimePanel(timeline=SAMPLE),
        collapse_panels=True,
    )
