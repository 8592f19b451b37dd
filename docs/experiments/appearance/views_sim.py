"""Shipped templates built with 1, 2, 4, ... views, matched on the simulated unseen instances
(docs/appearance.md, section 5f): `bench matching`'s scenes, only the shipped template, table in,
coarse+fine. Chooses SHIPPED_VIEWS on simulated data, not on the scans.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python views_sim.py N_SCENES OUT.json 1,4,8,16 mug tool drawer
"""

import json
import sys
import tempfile
import time
from pathlib import Path

from kdil_studio.bench import matching_accuracy as ma
from kdil_studio.bench.shipped_templates import build_shipped_templates
from kdil_studio.features.registry import get_extractor

original = ma.match_all


def main(n: int, out: str, views: list[int], categories: list[str]) -> None:
    extractor = get_extractor("kdil-dense")
    tally, start = ma.Tally(), time.time()
    with tempfile.TemporaryDirectory() as tmp:
        dirs = {v: Path(tmp) / f"views{v}" for v in views}
        for v, d in dirs.items():
            build_shipped_templates(d, views=v)
            print(f"built {v} views ({time.time() - start:.0f} s)", flush=True)
        for category in categories:
            for v, d in dirs.items():
                def shipped_only(tally, cat, backend_name, templates, truths, scene, params, seed, tables=("in", "removed"),
                                 groups=None, results=None, v=v):
                    if backend_name != ma.ORACLE and "shipped" in templates:
                        original(tally, cat, f"{backend_name} views {v}", {"shipped": templates["shipped"]}, truths, scene,
                                 params, seed, tables=("in",), groups=groups)
                ma.match_all = shipped_only
                ma.run_category(category, extractor, n, tally=tally, templates_dir=d)
                print(f"{category} views {v} ({time.time() - start:.0f} s)", flush=True)
    rows = [r for r in tally.rows(ma.ROW_FIELDS) if r["method"] == "coarse+fine" and r["category"] in categories]
    with open(out, "w") as f:
        json.dump(rows, f, indent=1)
    for r in rows:
        print(f"{r['category']:<8}{r['backend']:<22}{r['method']:<13}{r['mean_error_cm']:.2f} cm / {100 * r['matched_rate']:.0f} %")
    print(f"wall {time.time() - start:.0f} s")


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2], [int(v) for v in sys.argv[3].split(",")], sys.argv[4:])
