"""The shipped mug template on the two scanned mugs under the five renderings of
`bench matching --renderer all` (docs/appearance.md, section 5d): the scan bench's
`template = shipped` rows and its handle check (`bench.scans.run`), 31 poses each, shipped
weights and templates. The whole bench gives the same rows; this runs only the mugs.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=1 python shipped_mugs.py OUT.json
"""

import json
import sys

from kdil_studio.bench import scans
from kdil_studio.features.registry import get_extractor


def main(out: str) -> None:
    rows, info = scans.run(get_extractor("kdil-dense"), renderings=scans.RENDERER_SETS["all"],
                           folders=("mug_ycb_025", "mug_gso_cole_blue"), echo=print)
    for r in rows:
        if r["template"] == "shipped" and r["table"] == "in" and r["backend"] != "oracle":
            handles = info[r["category"]].get("shipped_handle_on_handle", {}).get(r["method"])
            print(f"{r['category']} {r['method']}: {r['mean_error_cm']:.2f} cm / {100 * r['matched_rate']:.0f} %, "
                  f"handles on the handle {handles}")
    with open(out, "w") as f:
        json.dump({"rows": rows, "info": info}, f, indent=1, default=str)


if __name__ == "__main__":
    main(sys.argv[1])
