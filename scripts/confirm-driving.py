"""Issue 30 item 5: do the vector driving results hold on seeds the screen never used?

Reads eval.csv of every finished run under the screen's grid (seeds 1-5) and the
confirmation grid (seeds 6-10), and prints per config: steps to the threshold, first reach and
held (the first evaluation from which 3 in a row average at least it; as `learner aggregate`),
mean over seeds for each set, and one-sided Mann-Whitney p-values of each config against SAC
and against RLPD mixing (`sac-rlpd`) on the held steps, per set and pooled. A seed that never
reached the threshold counts at the end of its run. Uses scipy.

    .deps/venv/bin/python scripts/confirm-driving.py [THRESHOLD] [STEPS]
"""

import csv
import glob
import os
import statistics
import sys

from scipy.stats import mannwhitneyu

ROOT = os.path.join(os.path.dirname(__file__), "..", "results")
SCREEN = os.path.join(ROOT, "grid-lane-change-ss-30k")
CONFIRM = os.path.join(ROOT, "grid-lane-change-ss-30k-confirm")
threshold = float(sys.argv[1]) if len(sys.argv) > 1 else 506.0
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 30000


def reach(rows, held):
    if held:
        for i in range(len(rows) - 2):
            if sum(r[1] for r in rows[i : i + 3]) / 3 >= threshold:
                return rows[i][0]
    else:
        for s, v in rows:
            if v >= threshold:
                return s
    return rows[-1][0]


def runs(grid, config):
    out = {}
    for path in glob.glob(os.path.join(grid, config, "lane-change-v0", "seed-*", "eval.csv")):
        with open(path) as f:
            rows = [(float(r["step"]), float(r["return_mean"])) for r in csv.DictReader(f)]
        if rows and rows[-1][0] >= steps:
            out[int(path.split("seed-")[1].split(os.sep)[0])] = rows
    return out


configs = sorted(os.path.basename(p) for p in glob.glob(os.path.join(CONFIRM, "*")) if os.path.isdir(p))
table = {}
for c in configs:
    s, k = runs(SCREEN, c), runs(CONFIRM, c)
    table[c] = {
        name: ([reach(r, False) for r in d.values()], [reach(r, True) for r in d.values()])
        for name, d in [("screen", s), ("confirm", k)]
    }


def fmt(v):
    return f"{statistics.mean(v) / 1000:.1f}k (n={len(v)})" if v else "–"


def p(a, b):
    return f"{mannwhitneyu(a, b, alternative='less').pvalue:.2f}" if len(a) > 1 and len(b) > 1 else "–"


print(f"threshold {threshold}, {len(configs)} configs; held steps unless said; p: one-sided Mann-Whitney, fewer steps")
print("| config | first, seeds 1-5 | first, confirm | held, seeds 1-5 | held, confirm | p vs sac (confirm) | p vs sac-rlpd (confirm) | p vs sac-rlpd (all 10) |")
print("|---|---|---|---|---|---|---|---|")
for c in configs:
    t = table[c]
    held_c, held_s = t["confirm"][1], t["screen"][1]
    sac_c = table.get("sac", {}).get("confirm", ([], []))[1]
    rlpd_c = table.get("sac-rlpd", {}).get("confirm", ([], []))[1]
    rlpd_all = rlpd_c + table.get("sac-rlpd", {}).get("screen", ([], []))[1]
    print(f"| {c} | {fmt(t['screen'][0])} | {fmt(t['confirm'][0])} | {fmt(held_s)} | {fmt(held_c)} | "
          f"{p(held_c, sac_c) if c != 'sac' else ''} | {p(held_c, rlpd_c) if c != 'sac-rlpd' else ''} | "
          f"{p(held_c + held_s, rlpd_all) if c != 'sac-rlpd' else ''} |")
