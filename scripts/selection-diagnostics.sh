#!/usr/bin/env bash
# Whether selective sampling's choices were informed: for every run under the given grid or run
# folders, the mean over selection.csv rows from step FROM on (default 6000, after the first
# rebuilds) of one_cluster_frac (the model could not tell the m candidates apart), value_spread
# (std of the candidates' values at a state / std of η over the buffer), return_corr (Spearman
# of the chosen value vs the discounted return of the next 100 steps), margin_corr (the same for
# the chosen candidate's value less the candidates' mean: the state's own value taken out) and
# proposed_frac (choices that took an expert proposal) and select_us. A column a run's CSV does
# not have shows as –.
# Usage: scripts/selection-diagnostics.sh [--from STEP] DIR...   (prints a Markdown table)
set -euo pipefail
from=6000
if [ "${1:-}" = "--from" ]; then from=$2; shift 2; fi
[ $# -gt 0 ] || { echo "usage: $0 [--from STEP] DIR..." >&2; exit 2; }
echo "| run | rows | one_cluster_frac | value_spread | return_corr | margin_corr | proposed_frac | select µs | last eval |"
echo "|---|---|---|---|---|---|---|---|---|"
# -L: a grid may link runs of another grid (issue 32's confirmation does).
find -L "$@" -name selection.csv | sort | while read -r f; do
  run=$(dirname "$f")
  eval_last=$(tail -n 1 "$run/eval.csv" | cut -d, -f3)
  awk -F, -v from="$from" -v run="$run" -v ev="$eval_last" '
    NR == 1 { for (i = 1; i <= NF; i++) col[$i] = i; next }
    $1 >= from {
      n++; oc += $col["one_cluster_frac"]; us += $col["select_us"]
      if ("value_spread" in col && $col["value_spread"] != "") { sn++; sp += $col["value_spread"] }
      if ("return_corr" in col && $col["return_corr"] != "") { rn++; rc += $col["return_corr"] }
      if ("margin_corr" in col && $col["margin_corr"] != "") { mn++; mc += $col["margin_corr"] }
      if ("proposed_frac" in col && $col["proposed_frac"] != "") { pn++; pf += $col["proposed_frac"] }
    }
    END {
      if (n == 0) { printf "| %s | 0 | | | | | | | |\n", run; exit }
      printf "| %s | %d | %.3f | %s | %s | %s | %s | %.0f | %.0f |\n", run, n, oc / n,
        sn ? sprintf("%.3f", sp / sn) : "–", rn ? sprintf("%.3f", rc / rn) : "–",
        mn ? sprintf("%.3f", mc / mn) : "–", pn ? sprintf("%.3f", pf / pn) : "–", us / n, ev
    }' "$f"
done
