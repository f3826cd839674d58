"""The Foxglove layout of the live view and the MCAP export, built with the SDK's own
layout types (``foxglove.layouts``); ``examples/foxglove-layout.json`` is
:func:`layout_json` of the paper's pair::

    python -m mavform.view.layout leader follower f2 > my-layout.json

Panels: a 3-D view in the z-up ``world`` frame (every vehicle's scene, the room and
the frames), a plot of the followers' tracking errors (norm, and z: the paper's
offset) and the leader's, the stations' phases, and a log of every event.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

import foxglove.layouts as fl

from mavform.view.scene import PALETTE, WORLD, WORLD_SCENE

_HEX = ["#{:02x}{:02x}{:02x}".format(*(round(c * 255) for c in col)) for col in PALETTE]


def layout(vehicles: Sequence[str] = ("leader", "follower")) -> fl.Layout:
    """The layout for the named vehicles (the first is drawn in the first colour, ...)."""
    scene = fl.BaseRendererSceneUpdateTopicSettings
    topics = {WORLD_SCENE: scene(visible=True)}
    topics.update({f"/{v}/scene": scene(visible=True) for v in vehicles})
    three_d = fl.ThreeDeePanel(title="formation (world: z up; poses NED in mocap_ned)",
                               config=fl.ThreeDeeConfig(
                                   follow_tf=WORLD, follow_mode="follow-none", topics=topics,
                                   layers={"grid": fl.BaseRendererGridLayerSettings(
                                       frame_id=WORLD, size=10, divisions=10, visible=True)},
                                   camera_state=fl.ThreeDeeCameraState(
                                       distance=9.0, phi=55.0, theta_offset=45.0,
                                       target=(0.5, -0.5, 1.0), perspective=True)))
    series = []
    for k, v in enumerate(vehicles):
        col = _HEX[k % len(_HEX)]
        series.append(fl.PlotSeries(value=f"/{v}/error.norm", label=f"{v} |error| (m)",
                                    color=col, timestamp_method="receiveTime"))
        series.append(fl.PlotSeries(value=f"/{v}/error.z", label=f"{v} z error (m)", color=col,
                                    line_style="dashed", timestamp_method="receiveTime"))
    plot = fl.PlotPanel(title="tracking error: position - reference (m)",
                        config=fl.PlotConfig(paths=series, show_legend=True,
                                             legend_display="top"))
    phases = fl.StateTransitionsPanel(title="ground-station phase", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=f"/{v}/status.phase", label=v) for v in vehicles]))
    log = fl.LogPanel(title="events (failsafes, phases, refusals)",
                      config=fl.LogConfig(show_name=True, show_level=True, show_time=True))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=plot), fl.SplitItem(proportion=1, content=phases),
        fl.SplitItem(proportion=2, content=log)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=right)]))


def layout_json(vehicles: Sequence[str] = ("leader", "follower")) -> str:
    """:func:`layout` as indented JSON (Foxglove: Layouts, Import from file)."""
    return json.dumps(json.loads(layout(vehicles).to_json()), indent=2) + "\n"


if __name__ == "__main__":  # pragma: no cover
    sys.stdout.write(layout_json(sys.argv[1:] or ("leader", "follower")))
