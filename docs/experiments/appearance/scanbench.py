import sys, json, time
import numpy as np
from kdil_studio.features.registry import get_extractor
from kdil_studio.bench import scans
n = int(sys.argv[1]); out = sys.argv[2]
kw = {}
if len(sys.argv) > 3: kw["renderer"] = sys.argv[3]
t = time.time()
rows, info = scans.run(get_extractor("kdil-dense"), n_poses=n, **kw)
json.dump(rows, open(out, "w"))
for r in rows:
    if r["table"] == "in" and r["backend"] != "oracle":
        print(r["category"], r["method"], f"{r['mean_error_cm']:.2f} / {100*r['matched_rate']:.0f}")
print("wall", time.time() - t)
