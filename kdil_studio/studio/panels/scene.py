"""The Scene tab of one browser: which frame and object it shows, and how the cloud is drawn."""

from __future__ import annotations

from typing import Any

CLICK_MODES = ("add keypoint", "add view of keypoint", "select object", "nothing")
"""What a click in the 3D view does (*add view of keypoint*: the selected keypoint is this point,
seen on this frame; the next keypoint is selected)."""
NONE = "-"
"""Dropdown value meaning "nothing to choose yet"."""
HELP = ("**Scene**: choose the dataset, episode and frame, and the object to annotate (or set *Click does* "
        "to *select object* and click it). The object's points are bright, the rest dimmed. Drag to orbit, "
        "right-drag to pan, scroll to zoom.")


class ScenePanel:
    """The Scene tab's handles (one browser's)."""

    def __init__(self, gui: Any, datasets: list[str], dataset: str, cameras: list[str], chosen: list[str],
                 color_mode: str, point_size_mm: float) -> None:
        self.help = gui.add_markdown(HELP)
        self.dataset = gui.add_dropdown("Dataset", datasets or [NONE], initial_value=dataset if datasets else NONE)
        self.episode = gui.add_slider("Episode", min=0, max=1, step=1, initial_value=0)
        self.frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
        self.object = gui.add_dropdown("Object", [NONE], initial_value=NONE)
        self.click_mode = gui.add_dropdown("Click does", CLICK_MODES, initial_value=CLICK_MODES[0],
                                           hint="add keypoint: only the selected object's points are picked; add view of "
                                                "keypoint: on another frame, click where the selected keypoint is")
        self.color_mode = gui.add_dropdown("Color by", ("rgb", "pca", "similarity"), initial_value=color_mode)
        self.point_size = gui.add_slider("Point size (mm)", min=1.0, max=12.0, step=0.5, initial_value=point_size_mm)
        with gui.add_folder("Cameras", expand_by_default=False):
            self.cameras: dict[str, Any] = {
                name: gui.add_checkbox(name, initial_value=not chosen or name in chosen) for name in cameras}
            """Camera name -> its checkbox (fuse this camera into the cloud)."""
            self.show_frustums = gui.add_checkbox("Show frustums", initial_value=True)
            self.show_workspace = gui.add_checkbox("Show workspace box", initial_value=True)
        self.frame_object = gui.add_button("Frame the object", hint="point the 3D view at the selected object")
        self.info = gui.add_markdown("")

    def chosen_cameras(self) -> list[str]:
        return [name for name, box in self.cameras.items() if box.value]
