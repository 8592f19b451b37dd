"""The shipped templates on scanned objects under the five renderings of
`bench matching --renderer all` (docs/appearance.md, sections 5d and 5e): the scan bench's
`template = shipped` rows and its handle check (`bench.scans.run`), 31 poses each, shipped
weights and templates. The whole bench gives the same rows; this runs only the scans named
(default: the two mugs), optionally with MatchParams fields overridden (a JSON argument).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=1 python shipped_on_scans.py OUT.json [FOLDER ...] ['{"part_rounds": 0}']
e.g.   python shipped_on_scans.py tools.json tool_ycb_030_fork tool_ycb_031_spoon tool_ycb_033_spatula
"""

import functools
import json
import sys

import kdil_studio.matching.params as params_module
from kdil_studio.bench import scans
from kdil_studio.features.registry import get_extractor


def main(out: str, folders: tuple[str, ...]) -> None:
    rows, info = scans.run(get_extractor("kdil-dense"), renderings=scans.RENDERER_SETS["all"], folders=folders,
                           echo=print)
    for r in rows:
        if r["template"] == "shipped" and r["table"] == "in" and r["backend"] != "oracle":
            handles = info[r["category"]].get("shipped_handle_on_handle", {}).get(r["method"])
            print(f"{r['category']} {r['method']}: {r['mean_error_cm']:.2f} cm / {100 * r['matched_rate']:.0f} %, "
                  f"handles on the handle {handles}")
    with open(out, "w") as f:
        json.dump({"rows": rows, "info": info}, f, indent=1, default=str)


if __name__ == "__main__":
    folders = tuple(a for a in sys.argv[2:] if not a.startswith("{"))
    for overrides in (json.loads(a) for a in sys.argv[2:] if a.startswith("{")):
        params_module.MatchParams = functools.partial(params_module.MatchParams, **overrides)  # scans.run reads it
    main(sys.argv[1], folders or ("mug_ycb_025", "mug_gso_cole_blue"))
