#!/usr/bin/env bash
# The paper's Table 1 on the simulated benchmark: a baseline (trained on synchronized data,
# P_S = 0) and an augmented model (stale-sensor augmentation, P_S = 1.25 %, t_J = 0.1 s),
# both `small` presets with the dt feature, evaluated on the synchronized and the
# camera-stale-100ms sets, the baseline also with the camera dropped at inference (Exp. 3),
# plus LiDAR-stale and radar-stale rows. Stale sets are assembled under the run's reference
# convention (the paper's `on-time` by default; docs/data.md), the camera-stale set also
# under `capture` (the motion-update approach) beside it. Writes docs/results.md with the
# table, the commands, the seeds and the wall time.
#
#   scripts/reproduce_table.sh [--bin <stalefusion>] [--curves] [-- --set train.steps=300 ...]
#
# Options: --baseline-config / --augmented-config <run.toml> (defaults
# configs/train/small-{baseline,augmented}.toml), --runs <dir> (default out/runs),
# --results <file> (default docs/results.md), --jobs 2 (trains both models at once, about
# 1.6x the throughput on 2 cores; their output then goes to <run>/run.log); arguments after
# `--` are `--set` overrides passed to every train and eval.
#
# Resumable: each model resumes from its last checkpoint; finished evaluations are kept.
# Budget: about 3 hours on a 2-core CPU with the configs as shipped.
set -euo pipefail
cd "$(dirname "$0")/.."

bin=()
curves=()
extra=()
base_cfg=configs/train/small-baseline.toml
aug_cfg=configs/train/small-augmented.toml
runs=out/runs
results=docs/results.md
jobs_max=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --bin) bin=("$2"); shift 2 ;;
        --curves) curves=(--staleness-curve); shift ;;
        --baseline-config) base_cfg="$2"; shift 2 ;;
        --augmented-config) aug_cfg="$2"; shift 2 ;;
        --runs) runs="$2"; shift 2 ;;
        --results) results="$2"; shift 2 ;;
        --jobs) jobs_max="$2"; shift 2 ;;
        --) shift; extra=("$@"); break ;;
        -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
done
if [[ ${#bin[@]} -eq 0 ]]; then
    cargo build --quiet --release -p stalefusion-cli
    bin=(target/release/stalefusion)
fi

start=$(date +%s)
train() {
    local cfg="$1" dir="$2"
    if [[ -d "$dir/model" && -f "$dir/model/model.json" ]]; then
        echo "$dir: trained, kept" >&2
        return
    fi
    local resume=()
    [[ -d "$dir/checkpoints" ]] && resume=(--resume)
    "${bin[@]}" train --config "$cfg" --out "$dir" --set 'name="'"$(basename "$dir")"'"' \
        "${resume[@]}" "${extra[@]}"
}
evaluate() {
    local cfg="$1" dir="$2" sets="$3"
    if [[ -f "$dir/eval/metrics.json" ]]; then
        echo "$dir/eval: evaluated, kept" >&2
        return
    fi
    "${bin[@]}" eval --config "$cfg" --checkpoint "$dir" --out "$dir/eval" --sets "$sets" \
        --set 'name="'"$(basename "$dir")"'"' "${curves[@]}" "${extra[@]}"
}

base="$runs/baseline"
aug="$runs/augmented"
source scripts/lib/jobs.sh
job "$base/run.log" train "$base_cfg" "$base"
job "$aug/run.log" train "$aug_cfg" "$aug"
jobs_wait
base_sets=synchronized,camera-stale-100ms,camera-stale-100ms@capture,camera-dropout,lidar-stale-100ms,radar-stale-100ms
aug_sets=synchronized,camera-stale-100ms,camera-stale-100ms@capture,lidar-stale-100ms,radar-stale-100ms
evaluate "$base_cfg" "$base" "$base_sets"
evaluate "$aug_cfg" "$aug" "$aug_sets"
table=$("${bin[@]}" table --intervals --metrics "$base/eval/metrics.json" "$aug/eval/metrics.json" --rows \
    synchronized:baseline,synchronized:augmented,camera-stale-100ms:baseline,camera-stale-100ms:augmented,camera-stale-100ms@capture:baseline,camera-stale-100ms@capture:augmented,camera-dropout:baseline,lidar-stale-100ms:baseline,lidar-stale-100ms:augmented,radar-stale-100ms:baseline,radar-stale-100ms:augmented)
wall=$(( $(date +%s) - start ))
# A hand-written discussion after a `<!-- discussion -->` line of the old file is kept.
discussion=""
if [[ -f "$results" ]]; then
    discussion=$(sed -n '/^<!-- discussion -->$/,$p' "$results")
fi
# The seed each model was trained with, from the resolved config saved with the run.
seed_of() { python3 -c "import sys,tomllib; print(tomllib.load(open(sys.argv[1],'rb'))['train']['seed'])" "$1/run.toml" 2>/dev/null || echo "?"; }
reference_of() { python3 -c "import sys,tomllib; print(tomllib.load(open(sys.argv[1],'rb'))['data']['sample'].get('reference','on-time'))" "$1/run.toml" 2>/dev/null || echo "?"; }
train_s() { python3 -c "import json,sys; r=[json.loads(l) for l in open(sys.argv[1])]; print(round(r[-1]['wall_s']))" "$1/metrics.jsonl" 2>/dev/null || echo "?"; }
{
    echo "# Results: Table 1 on the simulated benchmark"
    echo
    echo "Written by \`scripts/reproduce_table.sh\` on $(date -u +%Y-%m-%d) ($(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))."
    echo
    echo "Rows as in the paper: 1a/1b synchronized (baseline / augmented), 2a/2b camera stale by"
    echo "100 ms, 3 the baseline with the camera dropped at inference; then LiDAR- and radar-stale"
    echo "sets. Both models: \`small\` preset, dt feature on, training seed $(seed_of "$base") / $(seed_of "$aug") (baseline / augmented, \`[train] seed\`),"
    echo "simulated data \`configs/sim/default.toml\` (its own seed), every 5th log for validation."
    echo "Stale sets under the reference convention the models were trained with, \`$(reference_of "$base")\` / \`$(reference_of "$aug")\`"
    echo "(\`on-time\`, the paper's: points and labels on time, only the pixels stale; docs/data.md);"
    echo "\`@capture\` rows under the motion-update convention (everything at the stale frame's time)."
    echo
    echo "$table"
    echo
    echo "Commands:"
    echo
    echo '```sh'
    echo "scripts/reproduce_table.sh ${extra[*]:-}"
    echo "# which runs"
    echo "stalefusion train --config $base_cfg --out $base ${extra[*]:-}"
    echo "stalefusion train --config $aug_cfg --out $aug ${extra[*]:-}"
    echo "stalefusion eval --config $base_cfg --checkpoint $base --sets $base_sets"
    echo "stalefusion eval --config $aug_cfg --checkpoint $aug --sets $aug_sets"
    echo '```'
    echo
    echo "Training wall time: baseline $(train_s "$base") s, augmented $(train_s "$aug") s; this invocation $wall s."
    if [[ -n "$discussion" ]]; then
        echo
        echo "$discussion"
    fi
} > "$results"
echo "$table"
echo "wall time of this invocation: $wall s; written to $results"
