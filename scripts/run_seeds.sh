#!/usr/bin/env bash
# Runs the cells of a sweep on this machine, --jobs at a time (1 torch thread each), skipping finished cells
# and resuming interrupted ones (each run resumes from its checkpoint by itself).
#
#   scripts/run_seeds.sh --jobs 2 --envs walker_walk --variants uniform minmax_kmeans --budgets 500 1000 --seeds 1 2 3
#   scripts/run_seeds.sh --dry-run ...          print the commands, run nothing
#   scripts/run_seeds.sh ... -- --precision bf16   flags after -- go to every run
#
# Every other option is scripts/sweep.py's (envs, variants, budgets, seeds, output dir). Each run's output
# goes to <output-dir>/logs/<cell>.log. The exit status is non-zero if any run failed.
# Runs use the `python` on PATH (activate the project's virtual environment first), or $PYTHON:
#   PYTHON=.venv/bin/python scripts/run_seeds.sh --jobs 2 --seeds 1 2 3
set -uo pipefail
cd "$(dirname "$0")/.."
jobs=1 dry=0 args=()
while [ $# -gt 0 ]; do
    case "$1" in
        --jobs) jobs="$2"; shift 2 ;;
        --dry-run) dry=1; shift ;;
        *) args+=("$1"); shift ;;
    esac
done
python=${PYTHON:-python}
lines=$("$python" scripts/sweep.py list --skip-done "${args[@]}") || exit 2
[ -n "$lines" ] || { echo "every cell is finished"; exit 0; }
if [ "$dry" = 1 ]; then
    printf '%s\n' "$lines" | cut -f2
    exit 0
fi
failed=0 running=0
while IFS=$'\t' read -r log cmd; do
    if [ "$running" -ge "$jobs" ]; then
        wait -n || failed=$((failed + 1))
        running=$((running - 1))
    fi
    mkdir -p "$(dirname "$log")"
    echo "start: $cmd"
    (eval "${cmd/#python /$python }" --num-threads 1 >>"$log" 2>&1; s=$?; echo "exit $s: $cmd"; exit $s) &
    running=$((running + 1))
done <<< "$lines"
while [ "$running" -gt 0 ]; do
    wait -n || failed=$((failed + 1))
    running=$((running - 1))
done
[ "$failed" = 0 ] || { echo "$failed run(s) failed; rerun the same command to resume them" >&2; exit 1; }
