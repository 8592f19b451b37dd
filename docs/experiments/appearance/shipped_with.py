"""The shipped mug template, rebuilt with other kdil-dense weights, on the scanned mugs
(docs/appearance.md, section 5d): `templates/mug.json`'s named keypoints made on the simulated
seen mug by `bench.shipped_templates.build_shipped_templates` with WEIGHTS, then the scan
bench's `template = shipped` rows and handle check (`bench.scans.run`) on both scanned mugs
under all five renderings of `bench matching --renderer all`.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=1 python shipped_with.py WEIGHTS OUT_DIR
"""

import json
import sys
from pathlib import Path

import kdil_studio.template.packaged as packaged
from kdil_studio.bench import scans
from kdil_studio.bench.shipped_templates import build_shipped_templates
from kdil_studio.features.registry import get_extractor


def main(weights: str, out_dir: str) -> None:
    out = Path(out_dir)
    build_shipped_templates(out / "templates", weights=Path(weights))
    packaged.SHIPPED_DIR = out / "templates"  # shipped_scan_templates reads the rebuilt templates
    extractor = get_extractor("kdil-dense", weights=Path(weights))
    rows, info = scans.run(extractor, renderings=scans.RENDERER_SETS["all"],
                           folders=("mug_ycb_025", "mug_gso_cole_blue"), echo=print)
    for r in rows:
        if r["template"] == "shipped" and r["table"] == "in" and r["method"] == "coarse+fine":
            handles = info[r["category"]].get("shipped_handle_on_handle", {}).get("coarse+fine")
            print(f"{r['category']}: {r['mean_error_cm']:.2f} cm / {100 * r['matched_rate']:.0f} %, "
                  f"handles on the handle {handles}")
    (out / "shipped_mugs.json").write_text(json.dumps({"rows": rows, "info": info}, indent=1, default=str))


if __name__ == "__main__":
    main(*sys.argv[1:3])
