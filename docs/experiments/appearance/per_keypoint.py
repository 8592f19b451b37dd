"""Per-keypoint rows of the shipped (or the FPS) template on one scan and rendering
(docs/appearance.md, sections 5d, 5e and 7): the scan bench (`bench.scans.run`) with its tally's
keypoint rows printed, optionally with MatchParams fields overridden for the whole run.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python per_keypoint.py FOLDER POSES RENDERING ['{"fine_radius": 0.05}'] [fps]
e.g.   python per_keypoint.py mug_gso_cole_blue 12 mujoco/textured
"""

import functools
import json
import sys

import kdil_studio.bench.tally as tally_module
import kdil_studio.matching.params as params_module
from kdil_studio.bench import scans
from kdil_studio.bench.matching_accuracy import ROW_FIELDS
from kdil_studio.features.registry import get_extractor


def main(folder: str, poses: int, rendering: str, overrides: dict, template: str) -> None:
    tallies = []

    class KeptTally(tally_module.Tally):
        def __init__(self) -> None:
            super().__init__()
            tallies.append(self)

    tally_module.Tally = KeptTally  # scans.run imports it at call time
    params_module.MatchParams = functools.partial(params_module.MatchParams, **overrides)
    scans.run(get_extractor("kdil-dense"), n_poses=poses, renderings=(rendering,), folders=(folder,))
    for r in tallies[0].keypoint_rows(ROW_FIELDS):
        if r["template"] == template and r["table"] == "in" and r["backend"] == "kdil-dense":
            print(f"{r['method']:<12}{r['keypoint']:<15}{r['mean_error_cm']:6.2f} cm {100 * r['matched_rate']:4.0f} %  "
                  f"hidden {100 * r['hidden_rate']:3.0f} %")


if __name__ == "__main__":
    extra = sys.argv[4:]
    fields = next((json.loads(a) for a in extra if a.startswith("{")), {})
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3], {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()},
         "fps" if "fps" in extra else "shipped")
