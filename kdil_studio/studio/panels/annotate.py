"""The Annotate tab of one browser: the current object's template draft, its keypoints, FPS, export."""

from __future__ import annotations

from typing import Any

NONE = "-"
KP_BUTTONS = ("Up", "Down", "Delete", "Drop views", "Clear")
HISTORY_BUTTONS = ("Undo", "Redo")
HELP = ("**Annotate**: click the object in the 3D view to add a keypoint (only its points are picked), or "
        "sample K keypoints by FPS below. Select a keypoint to rename (Enter), put in a part, move (gizmo), "
        "reorder or delete it. On other frames (another episode shows the object turned), set *Click does* to "
        "*add view of keypoint* and click each keypoint where it is: its feature becomes the mean of its views, "
        "which matches more reliably than one view's (*Add views by matching* does this for 4 episodes without "
        "clicks, best on a template of your own object, whose surface places the matches). Every edit is saved to `templates/<object>.json`, the "
        "file training uses.")


class AnnotatePanel:
    """The Annotate tab's handles (one browser's)."""

    def __init__(self, gui: Any, view: dict[str, Any]) -> None:
        self.help = gui.add_markdown(HELP)
        with gui.add_form(None) as self.name_form:
            self.template_name = gui.add_text("Template name", initial_value="",
                                              hint="Enter or Save name commits; the name exports use")
            self.save_name = gui.add_button("Save name")
        with gui.add_folder("Export"):
            self.export = gui.add_button("Export a copy", hint="templates/exports/<template name>.json in the session")
            self.export_info = gui.add_markdown("")
        self.keypoint = gui.add_dropdown("Keypoint", [NONE], initial_value=NONE)
        with gui.add_form(None) as self.kp_form:
            self.kp_name = gui.add_text("Keypoint name", initial_value="", hint="Enter renames the selected keypoint")
            self.rename = gui.add_button("Rename keypoint")
        with gui.add_form(None) as self.part_form:
            self.part = gui.add_text("Part", initial_value="",
                                     hint="Keypoints of one part (a mug's rim, its handle) scale and move together "
                                          "in fine matching; empty: none. Enter sets it")
            self.set_part = gui.add_button("Set part")
        self.kp_buttons = gui.add_button_group("Edit", KP_BUTTONS)
        self.match_views = gui.add_button(
            "Add views by matching", hint="Match the template on the first frame of 4 other training episodes and "
                                          "record each keypoint matched there as a view (look at them there; Drop "
                                          "views forgets a keypoint's)")
        self.align_surface = gui.add_checkbox(
            "Align surface", initial_value=True,
            hint="Record the object's surface around the keypoints, which fine matching aligns: best for your own "
                 "object; off for a template used on other instances of its category")
        self.undo_redo = gui.add_button_group("History", HISTORY_BUTTONS)
        self.gizmo = gui.add_checkbox("Move with gizmo (snaps to cloud)", initial_value=False)
        self.shipped = gui.add_button("Start from shipped template",
                                      hint="Replace this object's draft by the shipped template of its name")
        self.table = gui.add_markdown("")
        with gui.add_folder("Sample (FPS in the object mask)"):
            self.fps_k = gui.add_slider("K keypoints", min=3, max=20, step=1, initial_value=int(view["fps_k"]))
            self.w_pos = gui.add_slider("Position weight", min=0.0, max=2.0, step=0.05,
                                        initial_value=view["fps_weights"][0])
            self.w_color = gui.add_slider("Color weight", min=0.0, max=2.0, step=0.05,
                                          initial_value=view["fps_weights"][1])
            self.w_feat = gui.add_slider("Feature weight", min=0.0, max=2.0, step=0.05,
                                         initial_value=view["fps_weights"][2])
            self.fps_seed = gui.add_number("Seed", initial_value=int(view["fps_seed"]), step=1)
            self.sample = gui.add_button("Sample")

    def weights(self) -> tuple[float, float, float]:
        return (float(self.w_pos.value), float(self.w_color.value), float(self.w_feat.value))
