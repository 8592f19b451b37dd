"""The Inspect tab of one browser: heatmaps, matching on this frame, "Match all", stored matches."""

from __future__ import annotations

from typing import Any

import numpy as np

NONE = "-"
TOP1_COLOR = (255, 140, 0)
"""Orange: top-1 (nearest feature)."""
COARSE_COLOR = (30, 144, 255)
"""Blue: coarse (RANSAC + Umeyama with scale)."""
FINE_COLOR = (220, 20, 60)
"""Crimson: fine (neighbourhood refinement), the paper's answer (drawn on a grey cloud)."""
KEYPOINT_COLOR = (255, 215, 0)
"""Gold: template keypoints on their own frame."""
SELECTED_COLOR = (255, 0, 255)
"""Magenta: the selected keypoint."""
VIEW_COLOR = (0, 206, 209)
"""Turquoise: keypoints' views clicked on this frame (*Add view*)."""
SURFACE_COLOR = (255, 160, 170)
"""Pale crimson: the template's surface where fine matching aligned it (drawn with the fine keypoints)."""
METHODS = (("top1", "top-1", TOP1_COLOR), ("coarse", "coarse", COARSE_COLOR), ("fine", "fine", FINE_COLOR))
"""(key, label, colour) of each method drawn."""
HELP = ("**Inspect**: *Heatmap* colours the cloud by how much each point looks like the chosen keypoint. "
        "*Match this frame* runs top-1, coarse and fine on the current object: while a match is shown the "
        "cloud turns grey and each marker is labelled. *Match all* matches every episode as training will.")


def _swatch(color: tuple[int, int, int]) -> str:
    r, g, b = color
    return (f'<span style="display:inline-block;width:0.8em;height:0.8em;border-radius:50%;'
            f'background:rgb({r},{g},{b});margin:0 0.3em 0 0.8em"></span>')


def legend_html() -> str:
    """The match legend (always shown): a swatch per method and the template markers."""
    items = "".join(f"{_swatch(c)}{label}" for _, label, c in METHODS)
    return (f'<div style="font-size:0.8em">{items}{_swatch(KEYPOINT_COLOR)}template (its own frame)'
            f'{_swatch(VIEW_COLOR)}views (this frame){_swatch(SELECTED_COLOR)}selected</div>')


def scale_html(what: str) -> str:
    """A colour bar of the heatmap's colour map (turbo), 0 to 1, and what it shows."""
    from kdil_studio.features.similarity import colormap

    stops = ", ".join(f"rgb({r},{g},{b})" for r, g, b in colormap(np.linspace(0, 1, 11)))
    return (f'<div style="font-size:0.8em">{what}<div style="height:0.7em;margin:0.2em 0;'
            f'background:linear-gradient(to right, {stops})"></div>'
            '<div style="display:flex;justify-content:space-between"><span>0 unlike</span>'
            '<span>cosine similarity, scaled</span><span>1 same feature</span></div></div>')


class InspectPanel:
    """The Inspect tab's handles (one browser's)."""

    def __init__(self, gui: Any) -> None:
        self.help = gui.add_markdown(HELP)
        self.keypoint = gui.add_dropdown("Heatmap keypoint", [NONE], initial_value=NONE)
        self.heatmap = gui.add_button("Heatmap of selected keypoint")
        self.scale = gui.add_html("")
        self.match = gui.add_button("Match this frame")
        self.legend = gui.add_html(legend_html())
        self.show: dict[str, Any] = {key: gui.add_checkbox(f"Show {label}", initial_value=True)
                                     for key, label, _ in METHODS}
        """Method key -> its checkbox (draw that method's markers)."""
        self.links = gui.add_checkbox("Links template → fine", initial_value=False,
                                      hint="a line from each template keypoint to its fine match")
        self.labels = gui.add_checkbox("Label markers", initial_value=True)
        self.match_info = gui.add_markdown("")
        self.match_all = gui.add_button("Match all episodes")
        self.progress = gui.add_progress_bar(0.0, visible=False)
        self.match_all_info = gui.add_markdown("")
        self.jump = gui.add_dropdown("Jump to result", [NONE], initial_value=NONE)
        self.run_matches = gui.add_dropdown("Matches a run trained on", [NONE], initial_value=NONE)
