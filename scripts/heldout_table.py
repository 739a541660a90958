"""Print a markdown row of held-out scores from ``simplerecon reconstruct`` outputs.

Usage: python scripts/heldout_table.py NAME=OUT_DIR [NAME=OUT_DIR ...]
(OUT_DIR holds the combined scores.json of scripts/eval_heldout.sh). Depth metrics are frame-averaged
over all scans (the official protocol), mesh metrics the mean over scans."""

import json
import sys

print(
    "| model | abs_rel | sq_rel | rmse (m) | a5 % | a10 % | a25 % | acc (cm) | comp (cm) | chamfer (cm) | precision | recall | F@5cm |"
)
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for arg in sys.argv[1:]:
    name, path = arg.split("=", 1)
    s = json.load(open(f"{path}/scores.json"))
    d, m = s["depth"]["frame_average"], s["mesh"]["scene_average"]  # depth: frames pooled; mesh: scene mean
    print(
        f"| {name} | {d['abs_rel']:.3f} | {d['sq_rel']:.3f} | {d['rmse']:.3f} | {d['a5']:.1f} | {d['a10']:.1f} | {d['a25']:.1f} | "
        f"{100 * m['acc']:.1f} | {100 * m['comp']:.1f} | {100 * m['chamfer']:.1f} | {m['precision']:.3f} | {m['recall']:.3f} | {m['fscore']:.3f} |"
    )
