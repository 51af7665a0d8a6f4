#!/usr/bin/env bash
# The P_S sweep of the paper's Figure 4: one model per stale-sample ratio P_S, each evaluated
# on the synchronized and the camera-stale-100ms sets, then F1 normalized by the P_S = 0
# model, as a table and a figure.
#
#   scripts/sweep_ps.sh                      # run every missing run here, then collect
#   scripts/sweep_ps.sh --print-commands     # one command line per run (e.g. for a SLURM
#                                            # job array: sed -n "${SLURM_ARRAY_TASK_ID}p")
#   scripts/sweep_ps.sh --collect            # only the final table and figure
#
# Options: --config <run.toml> (default configs/train/small-augmented.toml),
#          --values "0 0.0125 0.05 0.1 0.2 0.5", --out <dir> (default out/sweep),
#          --bin <stalefusion binary> (default: cargo run --release),
#          --jobs N (runs N at once; 2 trains about 1.6x the runs per hour of 1 on 2 cores,
#          each run's output then goes to <out>/ps-<P_S>/run.log).
# Resumable: finished runs (with eval/metrics.json) are skipped, interrupted ones resume from
# their last checkpoint. Arguments after `--` are `--set` overrides passed to `train` and
# `eval` (e.g. `-- --set train.steps=500`).
set -euo pipefail
cd "$(dirname "$0")/.."
self=scripts/$(basename "$0")

config=configs/train/small-augmented.toml
values="0 0.0125 0.05 0.1 0.2 0.5"
out=out/sweep
mode=run
jobs_max=1
bin=()
extra=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --config) config="$2"; shift 2 ;;
        --values) values="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        --bin) bin=("$2"); shift 2 ;;
        --jobs) jobs_max="$2"; shift 2 ;;
        --print-commands) mode=print; shift ;;
        --collect) mode=collect; shift ;;
        --no-collect) mode=nocollect; shift ;;
        --) shift; extra=("$@"); break ;;
        -h|--help) sed -n '2,18p' "$0"; exit 0 ;;
        *) echo "unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
done
if [[ ${#bin[@]} -eq 0 ]]; then
    bin=(cargo run --quiet --release -p stalefusion-cli --)
fi

# One run: train (resuming if it was interrupted) and evaluate.
one() {
    local ps="$1" name="ps-$1" dir="$out/ps-$1"
    if [[ -f "$dir/eval/metrics.json" ]]; then
        echo "$name: done, skipped" >&2
        return
    fi
    local sets=(--set "name=\"$name\"")
    if [[ "$ps" == "0" ]]; then
        sets+=(--set 'data.sample.mode={kind="synchronized"}')
    else
        sets+=(--set "data.sample.mode={kind=\"augmented\",p_s=$ps,t_j=0.1}")
    fi
    local resume=()
    [[ -d "$dir/checkpoints" ]] && resume=(--resume)
    "${bin[@]}" train --config "$config" --out "$dir" "${sets[@]}" "${resume[@]}" "${extra[@]}"
    "${bin[@]}" eval --config "$config" --checkpoint "$dir" --out "$dir/eval" "${sets[@]}" \
        --sets synchronized,camera-stale-100ms "${extra[@]}"
}

if [[ "$mode" == print ]]; then
    for ps in $values; do
        printf '%q --config %q --values %q --out %q --no-collect' "$self" "$config" "$ps" "$out"
        [[ ${#extra[@]} -gt 0 ]] && printf ' --' && printf ' %q' "${extra[@]}"
        printf '\n'
    done
    printf '%q --config %q --values %q --out %q --collect\n' "$self" "$config" "$values" "$out"
    exit 0
fi

if [[ "$mode" != collect ]]; then
    source scripts/lib/jobs.sh
    for ps in $values; do
        job "$out/ps-$ps/run.log" one "$ps"
    done
    jobs_wait
fi
[[ "$mode" == nocollect ]] && exit 0
runs=()
for ps in $values; do runs+=("$out/ps-$ps"); done
"${bin[@]}" sweep-report --runs "${runs[@]}" --out "$out"
