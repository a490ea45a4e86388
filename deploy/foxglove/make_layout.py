"""Writes deploy/foxglove/fusiond-layout.json, the saved Foxglove layout of the live view and of converted
recordings (stylus 0): a 3D panel (scene, fused pose, truth, DMP, stereo fixes), plots of the position and
its sigma, the status document.  Built with the Foxglove SDK's layout classes; run it after changing topics:

    python deploy/foxglove/make_layout.py
"""

from __future__ import annotations

from pathlib import Path

import foxglove.layouts as L

OUT = Path(__file__).with_name("fusiond-layout.json")


def layout() -> L.Layout:
    pose = L.BaseRendererPoseTopicSettings
    three = L.ThreeDeePanel(title="stylus (frame fusion, m)", config=L.ThreeDeeConfig(
        follow_tf="fusion", fixed_frame="fusion", follow_mode="follow-none",
        topics={"/scene": L.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/stylus/0/pose": pose(visible=True, type="axis", axis_scale=0.5),
                "/stylus/0/truth": pose(visible=True, type="arrow", color="#22cc55"),
                "/stylus/0/dmp": pose(visible=False, type="axis", axis_scale=0.3)}))
    position = L.PlotPanel(title="tip position (mm)", config=L.PlotConfig(paths=[
        L.PlotSeries(value="/stylus/0/sigma.p_mm[0]", label="x"),
        L.PlotSeries(value="/stylus/0/sigma.p_mm[1]", label="y"),
        L.PlotSeries(value="/stylus/0/sigma.p_mm[2]", label="z")], show_legend=True))
    sigma = L.PlotPanel(title="pose sigma", config=L.PlotConfig(paths=[
        L.PlotSeries(value="/stylus/0/sigma.ps_mm", label="ps (mm)"),
        L.PlotSeries(value="/stylus/0/sigma.qs_deg", label="qs (deg)")], show_legend=True))
    status = L.RawMessagesPanel(title="status", config=L.RawMessagesConfig(topic_path="/status"))
    right = L.SplitContainer(direction="column", items=[L.SplitItem(content=position), L.SplitItem(content=sigma),
                                                        L.SplitItem(content=status)])
    return L.Layout(content=L.SplitContainer(direction="row", items=[L.SplitItem(proportion=2, content=three),
                                                                      L.SplitItem(proportion=1, content=right)]))


if __name__ == "__main__":
    OUT.write_text(layout().to_json() + "\n")
    print(f"wrote {OUT}")
