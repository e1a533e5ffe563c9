"""The Foxglove layout for replay files and live replays: the physical arm and the twins overlaid, errors, load, phase.

A layout is built with the official ``foxglove-sdk``'s typed layout API (``foxglove.layouts``) and the one for
the default variants (Wired, Wireless, FS) is shipped with the package as ``foxglove_layout.json``
(``gsc-replay foxglove-layout`` prints it; ``tests/test_foxglove.py`` checks that the shipped file is what the
builder makes). Every panel names topics of :mod:`gsc_replay.logs.topics` only. No file is written here.

One ``/robot_description`` serves every arm: the 3D panel has one URDF layer per arm, each reading the same
topic, the physical arm's without a frame prefix and each twin's with the prefix ``<variant>/``, so that its
links are drawn on the twin's frames ``<variant>/panda_link0`` ... of ``/tf``.
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib import resources

from gsc_replay.env import VARIANTS
from gsc_replay.logs import topics as T
from gsc_replay.study.replay_mcap import variant_slug

LAYOUT_FILE = "foxglove_layout.json"
"""The shipped layout (package data of ``gsc_replay.study``) for :data:`gsc_replay.env.VARIANTS`."""
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
"""One colour per variant, in order: its URDF overlay and its plot lines."""


def shipped_layout() -> str:
    """The shipped layout's JSON text (for the default variants)."""
    return resources.files("gsc_replay.study").joinpath(LAYOUT_FILE).read_text()


def build_layout(variants: Sequence[str] = VARIANTS) -> str:
    """The layout JSON for a replay of ``variants`` (needs ``foxglove-sdk``: ``pip install 'gsc-replay[viz]'``)."""
    import foxglove.layouts as fl  # noqa: PLC0415 - optional (the viz extra); only this builder needs it

    names = [variant_slug(v) for v in variants]
    color = {v: COLORS[i % len(COLORS)] for i, v in enumerate(names)}
    layers: dict = {
        "grid": fl.BaseRendererGridLayerSettings(layer_id="foxglove.Grid", instance_id="grid", frame_id="world",
                                                 size=2, divisions=20),
        "physical": fl.BaseRendererUrdfLayerSettings(instance_id="physical", label="physical arm (the log)",
                                                     source_type="topic", topic=T.TOPIC_ROBOT_DESCRIPTION,
                                                     display_mode="visual", opacity=1.0),
    }
    topics: dict = {T.TOPIC_OBJECT_POSE: fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.1)}
    for k, v in enumerate(names):
        layers[f"twin_{v}"] = fl.BaseRendererUrdfLayerSettings(
            instance_id=f"twin_{v}", label=f"twin: {variants[k]}", source_type="topic",
            topic=T.TOPIC_ROBOT_DESCRIPTION, frame_prefix=f"{v}/", display_mode="visual",
            fallback_color=color[v], opacity=0.45, order=k + 2)
        topics[T.twin_topic(v, T.TWIN_OBJECT_POSE)] = fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color=color[v])
    three_d = fl.ThreeDeePanel(title="physical arm and twins", config=fl.ThreeDeeConfig(
        follow_tf=T.WORLD_FRAME, layers=layers, topics=topics,
        camera_state=fl.ThreeDeeCameraState(distance=2.2, phi=60, theta_offset=135, target_offset=(0.4, 0.0, 0.3),
                                            perspective=True)))

    def plot(title: str, suffix: str, y_label: str, skip_wired: bool = False) -> fl.PlotPanel:
        series = [fl.PlotSeries(value=f"{T.twin_topic(v, suffix)}.data", label=variants[k], color=color[v],
                                timestamp_method="receiveTime")
                  for k, v in enumerate(names) if not (skip_wired and v == "wired")]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True, legend_display="top",
                                                              y_axis_label=y_label, x_axis_val="timestamp"))

    phase = fl.StateTransitionsPanel(title="phase", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value=f"{T.TOPIC_PHASE}.data", label="log (scripted controller)"),
        *[fl.StateTransitionsSeries(value=f"{T.twin_topic(v, T.TWIN_FS_PHASE)}.data", label=f"FS ({variants[k]})")
          for k, v in enumerate(names) if v == "fs" or v.startswith("fs_")],
    ]))
    side = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=plot("joint-angle error (normalised)", T.TWIN_ERROR_ANGLE, "e_q")),
        fl.SplitItem(content=plot("joint-velocity error (normalised)", T.TWIN_ERROR_VELOCITY, "e_dq")),
        fl.SplitItem(content=plot("load: bytes sent per 1 ms slot", T.TWIN_SENT_BYTES, "bytes")),
        fl.SplitItem(proportion=0.6, content=phase),
    ])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1.3, content=three_d), fl.SplitItem(content=side)]))
    return layout.to_json()
