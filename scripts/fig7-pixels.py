"""Issue 30 item 6: Fig. 7 from pictures beside the vector observation and the paper.

For every config of the picture grid (results/grid-lane-change-pixels-fig7) and the same config
of the vector driving grids (results/grid-lane-change-ss-30k, seeds 1-5, and -confirm, seeds
6-10), prints steps and wall seconds to the threshold, first reach and held (the first
evaluation from which 3 in a row average at least it, as `learner aggregate`), mean ± sample std
over the seeds that finished, the change of the means against SAC's (the paper's measure: −46.7 %
steps, −28.5 % wall time for selective sampling against SAC on LGSVL pictures), a one-sided
Mann-Whitney p of the held steps against SAC's (with the number of configs compared: read the
smallest p with that many in mind), and the picture runs' one_cluster_frac and margin_corr
(mean over selection.csv rows from step 6000 on, then over seeds). A seed that never reached the
threshold counts at the end of its run, and is counted in the "reached" column. Then each
seed's first / held steps and last return, for the per-seed table in docs/benchmarks.md. Uses scipy.

    .deps/venv/bin/python scripts/fig7-pixels.py [PICTURE_GRID] [THRESHOLD]
"""

import csv
import glob
import os
import statistics
import sys

from scipy.stats import mannwhitneyu

ROOT = os.path.join(os.path.dirname(__file__), "..", "results")
PICTURES = sys.argv[1] if len(sys.argv) > 1 else os.path.join(ROOT, "grid-lane-change-pixels-fig7")
VECTOR = [os.path.join(ROOT, "grid-lane-change-ss-30k"), os.path.join(ROOT, "grid-lane-change-ss-30k-confirm")]
THRESHOLD = float(sys.argv[2]) if len(sys.argv) > 2 else 506.0
ENV = "lane-change-v0"


def steps_of(run):
    """The run's own target, from its config.toml (a grid writes `steps = N` there)."""
    with open(os.path.join(run, "config.toml")) as f:
        for line in f:
            if line.startswith("steps"):
                return int(line.split("=")[1])
    raise ValueError(f"{run}/config.toml has no steps")


def finished_runs(grid, config):
    """eval.csv rows (step, wall s, return) of each run of `config` that reached its steps."""
    out = []
    for path in sorted(glob.glob(os.path.join(grid, config, ENV, "seed-*", "eval.csv"))):
        run = os.path.dirname(path)
        with open(path) as f:
            rows = [(float(r["step"]), float(r["wall_s"]), float(r["return_mean"])) for r in csv.DictReader(f)]
        if rows and rows[-1][0] >= steps_of(run):
            out.append((run, rows))
    return out


def reach(rows, held):
    """(step, wall s, reached) of the first evaluation at the threshold (or held from it)."""
    for i in range(len(rows)):
        window = rows[i : i + 3]
        if held and len(window) == 3 and sum(r[2] for r in window) / 3 >= THRESHOLD:
            return rows[i][0], rows[i][1], True
        if not held and rows[i][2] >= THRESHOLD:
            return rows[i][0], rows[i][1], True
    return rows[-1][0], rows[-1][1], False


def selection(run, start=6000):
    path = os.path.join(run, "selection.csv")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        rows = [r for r in csv.DictReader(f) if float(r["step"]) >= start]
    cols = {}
    for key in ("one_cluster_frac", "margin_corr"):
        vals = [float(r[key]) for r in rows if r.get(key) not in (None, "")]
        cols[key] = statistics.mean(vals) if vals else None
    return cols


def ms(v, scale=1.0, digits=0):
    if not v:
        return "–"
    m = statistics.mean(v) / scale
    if len(v) < 2:
        # One seed has no sample std; "± 0" would claim a spread of none.
        return f"{m:.{digits}f}"
    return f"{m:.{digits}f} ± {statistics.stdev(v) / scale:.{digits}f}"


def change(v, base):
    if not v or not base:
        return "–"
    return f"{100 * (statistics.mean(v) / statistics.mean(base) - 1):+.1f} %"


def summarise(runs):
    first = [reach(r, False) for _, r in runs]
    held = [reach(r, True) for _, r in runs]
    return {
        "runs": [run for run, _ in runs],
        "n": len(runs),
        "first_steps": [s for s, _, _ in first],
        "first_wall": [w for _, w, _ in first],
        "held_steps": [s for s, _, _ in held],
        "held_wall": [w for _, w, _ in held],
        "first_reached": sum(ok for _, _, ok in first),
        "held_reached": sum(ok for _, _, ok in held),
        "per_seed": [(run, f, h, rows[-1][2]) for (run, rows), f, h in zip(runs, first, held)],
    }


configs = sorted(os.path.basename(p) for p in glob.glob(os.path.join(PICTURES, "*")) if os.path.isdir(p))
pic = {c: summarise(finished_runs(PICTURES, c)) for c in configs}
vec = {c: summarise([r for g in VECTOR for r in finished_runs(g, c)]) for c in configs}
compared = sum(1 for c in configs if c != "sac" and pic[c]["n"] > 1)

print(f"threshold {THRESHOLD:g}; mean ± sample std over finished seeds; change: of the mean against SAC's")
print(f"p: one-sided Mann-Whitney of held steps against SAC's, {compared} configs compared with it")
print()
print("Pictures (64×64):")
print()
def header(*cols):
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))


header("config", "seeds", "first: steps", "first: wall s", "held: steps", "held: wall s", "reached first / held",
       "steps (held) vs SAC", "wall (held) vs SAC", "p", "one_cluster_frac", "margin_corr")
base = pic.get("sac")
for c in configs:
    t = pic[c]
    if t["n"] == 0:
        print(f"| {c} | 0 |" + " |" * 10)
        continue
    sel = [selection(run) for run in t["runs"]]
    sel = [s for s in sel if s]

    def diag(key):
        vals = [s[key] for s in sel if s[key] is not None]
        return ms(vals, digits=3) if vals else "–"

    p = "–"
    if c != "sac" and base and t["n"] > 1 and base["n"] > 1:
        p = f"{mannwhitneyu(t['held_steps'], base['held_steps'], alternative='less').pvalue:.2f}"
    print(f"| {c} | {t['n']} | {ms(t['first_steps'])} | {ms(t['first_wall'])} | {ms(t['held_steps'])} | "
          f"{ms(t['held_wall'])} | {t['first_reached']}/{t['n']} / {t['held_reached']}/{t['n']} | "
          f"{'' if c == 'sac' else change(t['held_steps'], base and base['held_steps'])} | "
          f"{'' if c == 'sac' else change(t['held_wall'], base and base['held_wall'])} | {'' if c == 'sac' else p} | "
          f"{diag('one_cluster_frac')} | {diag('margin_corr')} |")
print()
print("Per seed, steps to the threshold first / held (k steps; – never), and the last evaluation's return:")
print()
seeds = sorted({os.path.basename(run) for c in configs for run in pic[c]["runs"]}, key=lambda s: int(s.split("-")[1]))
header("config", *seeds)
def kilo(step, reached):
    return f"{step / 1000:g}k" if reached else "–"


for c in configs:
    cells = {os.path.basename(run): f"{kilo(f[0], f[2])} / {kilo(h[0], h[2])}, {last:.0f}"
             for run, f, h, last in pic[c]["per_seed"]}
    if cells:
        print(f"| {c} | " + " | ".join(cells.get(s, "") for s in seeds) + " |")
print()
print("The vector observation (seeds 1-10, the 30k-step driving grids), the same configs:")
print()
header("config", "seeds", "first: steps", "held: steps", "steps (first) vs SAC", "steps (held) vs SAC")
vbase = vec.get("sac")
for c in configs:
    if vec[c]["n"] == 0:
        print(f"| {c} | 0 | not run on the vector | | | |")
        continue
    t = vec[c]
    print(f"| {c} | {t['n']} | {ms(t['first_steps'])} | {ms(t['held_steps'])} | "
          f"{'' if c == 'sac' else change(t['first_steps'], vbase and vbase['first_steps'])} | "
          f"{'' if c == 'sac' else change(t['held_steps'], vbase and vbase['held_steps'])} |")
print()
print("The paper (LGSVL pictures, 10 seeds, test return 450): selective sampling against SAC, "
      "steps to the threshold −46.7 % (3×10⁴ → 1.6×10⁴), wall time −28.5 % (10,768 s → 7,701 s).")
