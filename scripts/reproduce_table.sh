#!/usr/bin/env bash
# The paper's Table 1 on the simulated benchmark: a baseline (trained on synchronized data,
# P_S = 0) and an augmented model (stale-sensor augmentation, P_S = 1.25 %, t_J = 0.1 s),
# both `small` presets with the dt feature, each at every training seed of --seeds, plus one
# augmented model trained under the `capture` reference convention. Each model is trained,
# its score thresholds are chosen on the calibration logs, and it is evaluated on the
# synchronized and camera-stale-100ms sets, the baseline also with the camera dropped at
# inference (Exp. 3), plus LiDAR-stale and radar-stale rows. The camera-stale set is assembled
# under both reference conventions, `@on-time` (the paper's: points and labels on time, only
# the pixels stale) and `@capture` (the motion-update approach; docs/data.md). Writes
# docs/results.md with the table, the commands, the seeds and the wall times.
#
#   scripts/reproduce_table.sh [--jobs 2] [--curves] [--on-vehicle] [-- --set train.steps=300 ...]
#   scripts/reproduce_table.sh --print-commands   # one line per model (a cluster job array:
#                                                 # sed -n "${SLURM_ARRAY_TASK_ID}p"), then
#                                                 # the line that collects the table
#
# Options: --seeds "1 2" (training seeds; seed 1's runs are baseline / augmented, seed N's
# baseline-sN / augmented-sN), --no-capture-model (skip augmented-capture), --only <run>
# (this model only, e.g. baseline-s2; with --no-collect), --curves (staleness curves, -200 ...
# +200 ms, of seed 1's baseline and augmented under both conventions, at most
# --curve-samples 300 frames per point), --on-vehicle (seed 1's models on the validation logs
# of configs/sim/busy.toml under the four stale-data policies), --baseline-config /
# --augmented-config <run.toml> (defaults configs/train/small-{baseline,augmented}.toml),
# --runs <dir> (default out/runs), --results <file> (default docs/results.md), --bin
# <stalefusion>, --jobs N (N models at once; 2 trains about 1.6x the samples per hour of one
# on 2 cores; each model's output then goes to <run>/run.log), --collect / --no-collect (only
# the table / no table); arguments after `--` are `--set` overrides passed to every command.
#
# Resumable: each model resumes from its last checkpoint; finished calibrations and
# evaluations are kept. Budget on 2 AVX-512 cores with --jobs 2: 50-95 min per pair of
# models (7000 steps each), so 2.5-4.5 h for the five.
set -euo pipefail
cd "$(dirname "$0")/.."
self=scripts/$(basename "$0")

bin=()
curves=0
on_vehicle=0
curve_samples=300
extra=()
base_cfg=configs/train/small-baseline.toml
aug_cfg=configs/train/small-augmented.toml
runs=out/runs
results=docs/results.md
jobs_max=1
seeds="1 2"
capture_model=1
only=""
mode=run
while [[ $# -gt 0 ]]; do
    case "$1" in
        --bin) bin=("$2"); shift 2 ;;
        --curves) curves=1; shift ;;
        --curve-samples) curve_samples="$2"; shift 2 ;;
        --on-vehicle) on_vehicle=1; shift ;;
        --baseline-config) base_cfg="$2"; shift 2 ;;
        --augmented-config) aug_cfg="$2"; shift 2 ;;
        --runs) runs="$2"; shift 2 ;;
        --results) results="$2"; shift 2 ;;
        --jobs) jobs_max="$2"; shift 2 ;;
        --seeds) seeds="$2"; shift 2 ;;
        --no-capture-model) capture_model=0; shift ;;
        --only) only="$2"; shift 2 ;;
        --print-commands) mode=print; shift ;;
        --collect) mode=collect; shift ;;
        --no-collect) mode=nocollect; shift ;;
        --) shift; extra=("$@"); break ;;
        -h|--help) sed -n '2,31p' "$0"; exit 0 ;;
        *) echo "unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
done

# The models: run name, config, and the --set overrides of its training.
models=()
for seed in $seeds; do
    suffix=""
    [[ "$seed" != 1 ]] && suffix="-s$seed"
    models+=("baseline$suffix|$base_cfg|train.seed=$seed")
    models+=("augmented$suffix|$aug_cfg|train.seed=$seed")
done
[[ "$capture_model" == 1 ]] && models+=("augmented-capture|$aug_cfg|train.seed=1 data.sample.reference=\"capture\"")

if [[ "$mode" == print ]]; then
    opts=(--seeds "$seeds" --runs "$runs" --baseline-config "$base_cfg" --augmented-config "$aug_cfg")
    [[ "$capture_model" == 0 ]] && opts+=(--no-capture-model)
    [[ "$curves" == 1 ]] && opts+=(--curves --curve-samples "$curve_samples")
    [[ "$on_vehicle" == 1 ]] && opts+=(--on-vehicle)
    tail=()
    [[ ${#extra[@]} -gt 0 ]] && tail=(-- "${extra[@]}")
    for m in "${models[@]}"; do
        printf '%q' "$self"
        printf ' %q' "${opts[@]}" --only "${m%%|*}" --no-collect "${tail[@]}"
        printf '\n'
    done
    printf '%q' "$self"
    printf ' %q' "${opts[@]}" --results "$results" --collect "${tail[@]}"
    printf '\n'
    exit 0
fi

if [[ ${#bin[@]} -eq 0 ]]; then
    cargo build --quiet --release -p stalefusion-cli
    bin=(target/release/stalefusion)
fi

start=$(date +%s)
base_sets=synchronized,camera-stale-100ms@on-time,camera-stale-100ms@capture,camera-dropout,lidar-stale-100ms,radar-stale-100ms
aug_sets=synchronized,camera-stale-100ms@on-time,camera-stale-100ms@capture,lidar-stale-100ms,radar-stale-100ms
policy_sets=on-vehicle+consume,on-vehicle+drop,on-vehicle+drop-camera,on-vehicle+threshold-150ms
# The busy logs hold 4 segments: every 2nd is validation.
busy=(--set 'data.sim.0.config="configs/sim/busy.toml"' --set 'data.sim.0.dir="out/sim/busy"'
    --set data.val_every=2)

# Whether the evaluation `$1` (metrics.json) holds every set of the comma list `$2`: an
# evaluation made before a set was added to the lists above is run again.
has_sets() {
    [[ -f "$1" ]] || return 1
    local s
    for s in ${2//,/ }; do
        grep -q "\"set\": *\"$s\"" "$1" || return 1
    done
}

# One model: train (resuming), calibrate, evaluate; what exists is kept.
one() {
    local name="$1" cfg="$2" overrides="$3"
    local dir="$runs/$name" sets=(--set "name=\"$name\"")
    for o in $overrides; do sets+=(--set "$o"); done
    sets+=("${extra[@]}")
    mkdir -p "$dir"
    if [[ ! -f "$dir/model/model.json" ]]; then
        local resume=()
        [[ -d "$dir/checkpoints" ]] && resume=(--resume)
        "${bin[@]}" train --config "$cfg" --out "$dir" "${sets[@]}" "${resume[@]}"
    fi
    [[ -f "$dir/model/calibration.json" ]] ||
        "${bin[@]}" calibrate --config "$cfg" --checkpoint "$dir" "${sets[@]}"
    local table_sets="$aug_sets"
    [[ "$name" == baseline* ]] && table_sets="$base_sets"
    has_sets "$dir/eval/metrics.json" "$table_sets" ||
        "${bin[@]}" eval --config "$cfg" --checkpoint "$dir" --out "$dir/eval" \
            --sets "$table_sets" "${sets[@]}"
    [[ "$name" == baseline || "$name" == augmented ]] || return 0
    if [[ "$curves" == 1 ]]; then
        # Under `capture` only the camera's curve differs: a stale sweep or radar buffer is
        # compensated to the on-time T_C under both conventions.
        local reference modalities
        for reference in on-time capture; do
            modalities=camera,lidar,radar
            [[ "$reference" == capture ]] && modalities=camera
            [[ -f "$dir/curve-$reference/staleness_curve.csv" ]] ||
                "${bin[@]}" eval --config "$cfg" --checkpoint "$dir" --out "$dir/curve-$reference" \
                    --sets synchronized --staleness-curve --curve-modalities "$modalities" \
                    --max-samples "$curve_samples" "${sets[@]}" \
                    --set "data.sample.reference=\"$reference\""
        done
    fi
    if [[ "$on_vehicle" == 1 ]] &&
        ! has_sets "$dir/eval-on-vehicle/metrics.json" "synchronized,$policy_sets"; then
        "${bin[@]}" eval --config "$cfg" --checkpoint "$dir" --out "$dir/eval-on-vehicle" \
            --sets "synchronized,$policy_sets" "${sets[@]}" "${busy[@]}"
    fi
}

if [[ "$mode" != collect ]]; then
    source scripts/lib/jobs.sh
    for m in "${models[@]}"; do
        IFS='|' read -r name cfg overrides <<< "$m"
        [[ -n "$only" && "$name" != "$only" ]] && continue
        job "$runs/$name/run.log" one "$name" "$cfg" "$overrides"
    done
    jobs_wait
fi
[[ "$mode" == nocollect ]] && exit 0

# The table: every row of every evaluated model, in the paper's order.
metrics=()
names=()
for m in "${models[@]}"; do
    name="${m%%|*}"
    if [[ -f "$runs/$name/eval/metrics.json" ]]; then
        metrics+=("$runs/$name/eval/metrics.json")
        names+=("$name")
    else
        echo "$runs/$name: not evaluated, left out of the table" >&2
    fi
done
[[ ${#metrics[@]} -gt 0 ]] || { echo "no evaluated model in $runs" >&2; exit 1; }
rows=()
for set in synchronized camera-stale-100ms@on-time camera-stale-100ms@capture camera-dropout \
    lidar-stale-100ms radar-stale-100ms; do
    for name in "${names[@]}"; do
        [[ "$set" == camera-dropout && "$name" != baseline* ]] && continue
        rows+=("$set:$name")
    done
done
table=$("${bin[@]}" table --intervals --metrics "${metrics[@]}" --rows "$(IFS=,; echo "${rows[*]}")")
policy_table=""
policy_metrics=()
for name in baseline augmented; do
    [[ -f "$runs/$name/eval-on-vehicle/metrics.json" ]] &&
        policy_metrics+=("$runs/$name/eval-on-vehicle/metrics.json")
done
if [[ ${#policy_metrics[@]} -gt 0 ]]; then
    policy_table=$("${bin[@]}" table --intervals --metrics "${policy_metrics[@]}")
    # What each policy did per model: its branches, the age of the data consumed, the time.
    for name in baseline augmented; do
        t="$runs/$name/eval-on-vehicle/table.md"
        [[ -f "$t" ]] || continue
        policy_table+=$'\n\n'"$name, samples per policy branch:"$'\n\n'
        policy_table+=$(sed -n '/^Samples per policy branch:$/,$p' "$t" | sed '1,2d')
    done
fi
wall=$(( $(date +%s) - start ))
# A hand-written discussion after a `<!-- discussion -->` line of the old file is kept.
discussion=""
if [[ -f "$results" ]]; then
    discussion=$(sed -n '/^<!-- discussion -->$/,$p' "$results")
fi
# Values of the resolved config saved with a run.
run_value() {
    python3 -c "
import sys, tomllib
c = tomllib.load(open(sys.argv[1] + '/run.toml', 'rb'))
print(eval(sys.argv[2], {}, {'c': c}))" "$1" "$2" 2>/dev/null || echo "?"
}
train_s() { python3 -c "import json,sys; r=[json.loads(l) for l in open(sys.argv[1])]; print(round(r[-1]['wall_s']))" "$1/metrics.jsonl" 2>/dev/null || echo "?"; }
first="$runs/${names[0]}"
{
    echo "# Results: Table 1 on the simulated benchmark"
    echo
    echo "Written by \`scripts/reproduce_table.sh\` on $(date -u +%Y-%m-%d) ($(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))."
    echo
    echo "Rows as in the paper: 1a/1b synchronized (baseline / augmented), 2a/2b camera stale by"
    echo "100 ms, 3 the baseline with the camera dropped at inference; then LiDAR- and radar-stale"
    echo "sets. Every model: \`small\` preset, dt feature on, $(run_value "$first" "c['train']['steps']") steps of"
    echo "$(run_value "$first" "c['data']['batch_size']") samples, simulated data \`$(run_value "$first" "c['data']['sim'][0]['config']")\`"
    echo "(its own seed), every $(run_value "$first" "c['data']['val_every']")th log for validation (at most"
    echo "$(run_value "$first" "c['eval']['max_samples']") frames per set), score thresholds chosen per class on the"
    echo "calibration logs. \`-sN\`: training seed N (\`[train] seed\`; no suffix: seed 1)."
    echo "\`augmented-capture\` is the augmented model trained under the \`capture\` convention."
    echo "\`@on-time\` rows: the paper's convention (points and labels on time, only the pixels"
    echo "stale; docs/data.md); \`@capture\`: the motion-update convention (everything at the"
    echo "stale frame's time, so only moving objects disagree with the image)."
    echo
    echo "$table"
    if [[ -n "$policy_table" ]]; then
        echo
        echo "On-vehicle policies (the paper's recommendation), seed 1's models on the validation"
        echo "logs of \`configs/sim/busy.toml\` (every 2nd of 4), \`on-vehicle\` mode: what had"
        echo "arrived by the decision time; \`+consume\` keeps every modality, \`+drop\` drops the"
        echo "stale one, \`+drop-camera\` drops a late image and consumes a late sweep,"
        echo "\`+threshold-150ms\` drops one staler than 150 ms:"
        echo
        echo "$policy_table"
    fi
    echo
    echo "Commands:"
    echo
    echo '```sh'
    echo "scripts/reproduce_table.sh --jobs 2 ${extra[*]:+-- ${extra[*]}}"
    echo "# which runs, per model <name> with its overrides (train.seed, data.sample.reference):"
    echo "stalefusion train --config <config> --out $runs/<name> --set 'name=\"<name>\"' <overrides>"
    echo "stalefusion calibrate --config <config> --checkpoint $runs/<name> <overrides>"
    echo "stalefusion eval --config $base_cfg --checkpoint $runs/baseline --sets $base_sets"
    echo "stalefusion eval --config $aug_cfg --checkpoint $runs/augmented --sets $aug_sets"
    echo '```'
    echo
    echo -n "Training wall time:"
    for name in "${names[@]}"; do echo -n " $name $(train_s "$runs/$name") s,"; done
    echo " this invocation $wall s."
    if [[ -n "$discussion" ]]; then
        echo
        echo "$discussion"
    fi
} > "$results"
echo "$table"
[[ -n "$policy_table" ]] && echo "$policy_table"
echo "wall time of this invocation: $wall s; written to $results"
