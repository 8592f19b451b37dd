"""Simulated rows (mug, tool; named/fps/shipped; table in) with verification on and off on the same scenes."""
import sys, json, time
from kdil_studio.bench import matching_accuracy as ma
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.params import MatchParams
n = int(sys.argv[1])
orig = ma.match_all
def both(tally, category, backend_name, templates, truths, scene, params, seed, tables=("in", "removed"), groups=None, results=None):
    if backend_name == ma.ORACLE:
        return orig(tally, category, backend_name, templates, truths, scene, params, seed, tables=("in",), groups=groups)
    orig(tally, category, backend_name + "+verify", templates, truths, scene, MatchParams(), seed, tables=("in",), groups=groups)
    orig(tally, category, backend_name + " noverify", templates, truths, scene, MatchParams(verify=False), seed, tables=("in",), groups=groups)
ma.match_all = both
ex = get_extractor("kdil-dense")
t = time.time()
tally = ma._Tally()
for cat in ("mug", "tool"):
    ma.run_category(cat, ex, n, tally=tally, templates_dir=ma.SHIPPED_DIR, echo=lambda s: print(s, flush=True))
rows = tally.rows(ma.ROW_FIELDS)
json.dump(rows, open(sys.argv[2], "w"))
for r in rows:
    print(r["category"], r["backend"], r["template"], r["method"], f"{r['mean_error_cm']:.2f} / {100*r['matched_rate']:.0f} / {r['median_ms']:.0f} ms")
print("wall", time.time() - t)
