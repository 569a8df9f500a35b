"""Issue 32 items 3-5: the confirmation's verdict on seeds the critic screen never used.

For every config and env of results/grid-critic-confirm-100k (linked runs followed), from each
finished seed's eval.csv and selection.csv: the return at 100k steps (mean and sample std over
seeds, each seed listed), the wall seconds of the run, and for selective rows margin_corr (mean of selection.csv rows from step 6000 on, as
scripts/selection-diagnostics.sh); the time-averaged return over the last 20 % comes from the
grid's summary.csv (`learner aggregate`, which defines it), so re-aggregate first. Then the winner's targets, fixed by issue 32 before any run:
its mean at 100k above the best published no-demonstration result at 100k, and margin_corr
above +0.1. A seed still running is left out and counted.

    python3 scripts/critic-confirm.py
"""

import csv
import os
import statistics

GRID = os.path.join(os.path.dirname(__file__), "..", "results", "grid-critic-confirm-100k")
STEPS = 100000
ENVS = ["hopper-v3", "halfcheetah-v3", "walker2d-v3"]
CONFIGS = ["sac", "rlpd", "ibrl-knn-rlpd", "crossq-512", "crossq-512-rlpd", "ibrl-knn-crossq-512-rlpd"]
WINNER = "ibrl-knn-crossq-512-rlpd"
SEEDS = [3, 4, 5]
# Issue 32's table: the best no-demonstration result at 100k (SimbaV2 UTD 8, BRO, CrossQ).
TARGET = {"hopper-v3": 2927, "halfcheetah-v3": 8330, "walker2d-v3": 3914}
MARGIN_TARGET = 0.1


def rows(path):
    """The complete lines of a CSV a run may still be writing (as `learner aggregate` reads it)."""
    with open(path) as f:
        text = f.read()
    return list(csv.DictReader(text[: text.rfind("\n") + 1].splitlines()))


def seed_result(run):
    ev = [(int(r["step"]), float(r["return_mean"]), float(r["wall_s"])) for r in rows(os.path.join(run, "eval.csv"))]
    ev = [e for e in ev if e[0] <= STEPS]
    if not ev or ev[-1][0] < STEPS:
        return None
    out = {"at": ev[-1][1], "wall": ev[-1][2]}
    sel = os.path.join(run, "selection.csv")
    if os.path.exists(sel):
        m = [float(r["margin_corr"]) for r in rows(sel) if int(r["step"]) >= 6000 and r.get("margin_corr")]
        if m:
            out["margin"] = sum(m) / len(m)
    return out


def fmt(xs, digits=0):
    if not xs:
        return "–"
    m = statistics.mean(xs)
    s = f"{m:.{digits}f}"
    return s + (f" ± {statistics.stdev(xs):.{digits}f}" if len(xs) > 1 else "")


def last20():
    """(env, config) -> 'mean ± std' of the time-averaged last 20 %, as summary.csv has it."""
    out = {}
    for r in rows(os.path.join(GRID, "summary.csv")):
        if r["statistic"] == "last20" and int(float(r["at"])) == STEPS:
            spread = f" ± {float(r['std']):.0f}" if int(r["seeds"]) > 1 else ""
            out[(r["env"], r["config"])] = f"{float(r['mean']):.0f}{spread}"
    return out


def main():
    late = last20()
    verdict = []
    for env in ENVS:
        print(f"### {env} (target at 100k > {TARGET[env]})\n")
        print("| config | seeds done | return @ 100k (per seed) | mean, last 20 % | wall s | margin_corr |")
        print("|---|---|---|---|---|---|")
        for config in CONFIGS:
            runs = [os.path.join(GRID, config, env, f"seed-{k}") for k in SEEDS]
            runs = [r for r in runs if os.path.exists(os.path.join(r, "eval.csv"))]
            done = [(os.path.basename(r), x) for r in runs if (x := seed_result(r)) is not None]
            at = [x["at"] for _, x in done]
            per = ", ".join(f"{s[5:]}: {x['at']:.0f}" for s, x in done)
            margins = [x["margin"] for _, x in done if "margin" in x]
            print(
                f"| {config} | {len(done)} of {len(SEEDS)} | {fmt(at)} ({per}) | {late.get((env, config), '–')} "
                f"| {fmt([x['wall'] for _, x in done])} | {fmt(margins, 3) if margins else ''} |"
            )
            if config == WINNER and at:
                verdict.append((env, len(done), statistics.mean(at), TARGET[env], margins))
        print()
    print("### The winner's targets\n")
    for env, n, mean, target, margins in verdict:
        gap = 100 * (mean / target - 1)
        says = "above" if mean > target else "below"
        m = f"margin_corr {min(margins):+.3f} to {max(margins):+.3f}" if margins else "no margin_corr"
        informed = "above" if margins and min(margins) > MARGIN_TARGET else "not above"
        print(f"- {env}: {mean:.0f} at 100k ({n} seeds), {says} {target} ({gap:+.1f} %); {m}, {informed} +{MARGIN_TARGET}")


if __name__ == "__main__":
    main()
