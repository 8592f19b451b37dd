"""Side-by-side coarse+fine rows of two `bench matching --json` results (docs/appearance.md, section 5d).

usage: python compare.py BASE.json NEW.json   # prints a markdown table per scan and rendering,
                                               # the procedural rows and the goal counts
"""

import json
import sys

RENDERINGS = ("mujoco/textured", "mujoco/untextured", "raycast/flat", "raycast/lambert", "raycast/untextured")


def rows(path):
    """{(category, template, method): (mean cm, rate)} of a result file's feature rows (not the
    oracle's), table in."""
    data = json.load(open(path))
    return {(r["category"], r["template"], r["method"]): (r["mean_error_cm"], r["matched_rate"])
            for r in data["rows"] if r["backend"] != "oracle" and r["table"] == "in"}


def cell(row):
    return "-" if row is None else f"{row[0]:.2f} / {100 * row[1]:.0f}"


def main(base_path, new_path):
    base, new = rows(base_path), rows(new_path)
    scans = sorted({c.split(" [")[0] for c, _, _ in base if c.startswith("scan:")})
    print("| scan | " + " | ".join(RENDERINGS) + " |")
    print("|---" * (len(RENDERINGS) + 1) + "|")
    met = {"base": 0, "new": 0}
    sums = {"base": [], "new": []}
    for scan in scans:
        cells = []
        for rendering in RENDERINGS:
            name = scan if rendering == "mujoco/textured" else f"{scan} [{rendering}]"
            key = (name, "fps", "coarse+fine")
            b, n = base.get(key), new.get(key)
            for tag, row in (("base", b), ("new", n)):
                if row is not None:
                    met[tag] += row[0] <= 1.5 and row[1] >= 0.9
                    sums[tag].append(row[0])
            cells.append(f"{cell(b)} → {cell(n)}")
        print(f"| {scan.removeprefix('scan:')} | " + " | ".join(cells) + " |")
    for category in ("mug", "tool", "drawer"):
        for template in ("named", "fps"):
            key = (category, template, "coarse+fine")
            print(f"procedural {category} {template}: {cell(base.get(key))} → {cell(new.get(key))}")
    for tag in ("base", "new"):
        print(f"{tag}: {met[tag]} of {len(sums[tag])} scan rows <= 1.5 cm / >= 90 %, mean {sum(sums[tag]) / len(sums[tag]):.2f} cm")


if __name__ == "__main__":
    main(*sys.argv[1:3])
