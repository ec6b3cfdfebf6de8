#!/usr/bin/env bash
# Keep the finished runs of the figure experiments across fresh checkouts.
#
#   scripts/experiment-results.sh save     # runs/experiments/paper -> results/paper (commit it)
#   scripts/experiment-results.sh restore  # results/paper -> runs/experiments/paper
#
# `sguide experiment` resumes a stopped experiment from its folder, but runs/ is not in git
# and a half-finished run's checkpoints (~100 MB, most of it the replay) are too big to
# commit. So only *finished* runs are kept: the files a figure is drawn from (done.json,
# metrics.csv, eval.csv, heldout.json) with the final policy and the logs, plus the folder's
# manifest. After `restore`, `sguide experiment NAME` counts them as done and trains only
# what is missing; a half-finished run starts again from scratch.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-runs/experiments/paper}
KEPT=${KEPT:-results/paper}
FILES=(done.json metrics.csv eval.csv heldout.json heldout.log train.log policy.safetensors)

case "${1:-}" in
save)
    [ -d "$RUNS" ] || { echo "experiment-results: no $RUNS" >&2; exit 1; }
    mkdir -p "$KEPT"
    cp "$RUNS/manifest.json" "$KEPT/manifest.json"
    n=0
    for done in "$RUNS"/*/seed*/done.json "$RUNS"/baselines/*/*/eval.json; do
        [ -f "$done" ] || continue
        run=$(dirname "$done")
        rel=${run#"$RUNS"/}
        case "$rel" in *.corrupt*) continue ;; esac
        mkdir -p "$KEPT/$rel"
        for f in "${FILES[@]}" eval.json eval.log; do
            [ -f "$run/$f" ] && cp "$run/$f" "$KEPT/$rel/$f"
        done
        n=$((n + 1))
    done
    echo "experiment-results: kept $n finished runs in $KEPT"
    ;;
restore)
    [ -d "$KEPT" ] || { echo "experiment-results: no $KEPT" >&2; exit 1; }
    mkdir -p "$RUNS"
    [ -f "$RUNS/manifest.json" ] || cp "$KEPT/manifest.json" "$RUNS/manifest.json"
    n=0
    for kept in "$KEPT"/*/seed*/ "$KEPT"/baselines/*/*/; do
        [ -d "$kept" ] || continue
        rel=${kept#"$KEPT"/}
        rel=${rel%/}
        if [ -e "$RUNS/$rel/done.json" ] || [ -e "$RUNS/$rel/eval.json" ]; then
            continue  # finished here already
        fi
        rm -rf "${RUNS:?}/$rel"  # a half-finished run of its own is superseded
        mkdir -p "$RUNS/$rel"
        cp -p "$kept"* "$RUNS/$rel/"
        n=$((n + 1))
    done
    echo "experiment-results: restored $n finished runs into $RUNS"
    ;;
*)
    echo "usage: scripts/experiment-results.sh save|restore" >&2
    exit 2
    ;;
esac
