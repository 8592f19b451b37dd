"""Simulated named rows (table in) with fine matching part by part and without, on the same
scenes (docs/appearance.md, section 5e): `bench matching`'s scenes and named template, matched
twice per scene, with MatchParams(part_rounds=0) and the default. A category given with a
trailing "+" also gets parts in its named template (e.g. drawer+, not in PART_OBJECTS).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=1 python parts_sim.py N_SCENES OUT.json mug tool drawer+
"""

import json
import sys
import time

from kdil_studio.bench import matching_accuracy as ma
from kdil_studio.bench import shipped_templates
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.params import MatchParams

original = ma.match_all


def both(tally, category, backend_name, templates, truths, scene, params, seed, tables=("in", "removed"),
         groups=None, results=None):
    if backend_name == ma.ORACLE:
        return
    named = {"named": templates["named"]}
    for label, rounds in (("parts", MatchParams().part_rounds), ("no parts", 0)):
        original(tally, category, f"{backend_name} {label}", named, truths, scene, MatchParams(part_rounds=rounds),
                 seed, tables=("in",), groups=groups)


def main(n: int, out: str, categories: list[str]) -> None:
    ma.match_all = both
    extractor = get_extractor("kdil-dense")
    tally, start = ma.Tally(), time.time()
    for spec in categories:
        category = spec.rstrip("+")
        if spec.endswith("+"):
            shipped_templates.PART_OBJECTS = (*shipped_templates.PART_OBJECTS, category)
        ma.run_category(category, extractor, n, tally=tally, echo=lambda s: print(s, flush=True))
    rows = tally.rows(ma.ROW_FIELDS)
    with open(out, "w") as f:
        json.dump(rows, f, indent=1)
    for r in rows:
        print(f"{r['category']:<8}{r['backend']:<22}{r['method']:<13}{r['mean_error_cm']:.2f} cm / "
              f"{100 * r['matched_rate']:.0f} %")
    print(f"wall {time.time() - start:.0f} s")


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2], sys.argv[3:])
