#!/usr/bin/env bash
# The detector ablation of docs/results.md ("The ablation rows"): every row trains
# configs/train/small-benchmark.toml (2500 steps of 4 samples) with one change, chooses the
# per-class score thresholds on the calibration logs (`stalefusion calibrate`), and evaluates
# the synchronized and camera-only sets on the validation logs, by range, under the BEV rule
# and under 2D IoU >= 0.5. Writes one table per rule to <runs>/table-{bev,iou}.md.
#
#   stalefusion simulate --config configs/sim/benchmark.toml --out out/sim/benchmark
#   scripts/ablation.sh [--bin <stalefusion>] [--runs out/ablation] [--rows all,seed2,...]
#                       [--jobs 2] [--steps N] [--seed N]
#
# --steps N trains every row N steps instead of the config's 2500 (the cosine schedule is
# stretched or shrunk to it), --seed N with seed N instead of 1; use a fresh --runs directory
# per budget and seed. The camera-pretrain row first trains configs/train/camera-pretrain.toml
# (the same --steps and --seed, into <runs>/camera-pretrain-stage) and starts from it.
#
# Resumable: a row resumes from its last checkpoint; trained models, calibrations and
# evaluations already written are kept (delete a row's directory to redo it). About 30 min
# per row at 2500 steps on 2 cores; rows are independent, and `--jobs 2` runs two at once
# (about 1.6x the rows per hour on 2 cores; each row's output then goes to <row>/run.log).
# At --steps 1000 two rows side by side take about 18 min with their evaluations.
set -euo pipefail
cd "$(dirname "$0")/.."

config=configs/train/small-benchmark.toml
runs=out/ablation
bin=()
wanted=""
jobs_max=1
steps=""
seed=""
while [[ $# -gt 0 ]]; do
    case "$1" in
        --bin) bin=("$2"); shift 2 ;;
        --runs) runs="$2"; shift 2 ;;
        --rows) wanted="$2"; shift 2 ;;
        --config) config="$2"; shift 2 ;;
        --jobs) jobs_max="$2"; shift 2 ;;
        --steps) steps="$2"; shift 2 ;;
        --seed) seed="$2"; shift 2 ;;
        -h|--help) sed -n '2,21p' "$0"; exit 0 ;;
        *) echo "unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
done
if [[ ${#bin[@]} -eq 0 ]]; then
    cargo build --quiet --release -p stalefusion-cli
    bin=(target/release/stalefusion)
fi

# name | the row's overrides (`--set` values, space separated; none for the reference row)
rows=(
    "all|"
    "center3d-absolute|model.override.head.center3d=\"absolute\""
    "no-depth-start|model.override.head.depth_from_points=false"
    "raw-point-features|model.override.pillars.scale_features=false model.override.pillars.real_point_norm=false"
    "backbone-lr-0.1|train.optim.backbone_lr_factor=0.1"
    "no-dense-heads|model.override.loss.dense_fused_weight=0 model.override.loss.dense_camera_weight=0"
    "dn-box-noise-0.4|model.override.head.box_noise_scale=0.4"
    "seed2|train.seed=2"
    "depth-once|model.override.head.depth_per_layer=false"
    "stride8-depth-cells|model.override.head.depth_fine_cells=false"
    "camera-pretrain|model.init_from=\"$runs/camera-pretrain-stage\" model.init_only=[\"backbone\",\"dense_camera\"]"
)
# What every row and the pre-training stage add to their overrides.
common=()
[[ -n "$steps" ]] && common+=(--set "train.steps=$steps")
[[ -n "$seed" ]] && common+=(--set "train.seed=$seed")
selected() {
    [[ -z "$wanted" ]] && return 0
    [[ ",$wanted," == *",$1,"* ]]
}

# Trains run config $1 into $2 with the rest as arguments, resuming; a finished run is kept.
train_once() {
    local cfg="$1" dir="$2"
    shift 2
    [[ -f "$dir/model/model.json" ]] && return
    local resume=()
    [[ -d "$dir/checkpoints" ]] && resume=(--resume)
    "${bin[@]}" train --config "$cfg" --out "$dir" "$@" "${resume[@]}"
}

# One row: train (resuming), calibrate, evaluate under both rules; what exists is kept.
row_run() {
    local name="$1" dir="$2"
    shift 2
    [[ "$name" == camera-pretrain ]] &&
        train_once configs/train/camera-pretrain.toml "$runs/camera-pretrain-stage" "${common[@]}"
    train_once "$config" "$dir" "$@"
    [[ -f "$dir/model/calibration.json" ]] ||
        "${bin[@]}" calibrate --config "$config" --checkpoint "$dir" "$@"
    [[ -f "$dir/eval-bev/metrics.json" ]] ||
        "${bin[@]}" eval --config "$config" --checkpoint "$dir" --out "$dir/eval-bev" \
            --sets synchronized,camera-only --by-range --model-name "$name" "$@"
    [[ -f "$dir/eval-iou/metrics.json" ]] ||
        "${bin[@]}" eval --config "$config" --checkpoint "$dir" --out "$dir/eval-iou" \
            --sets synchronized,camera-only --iou --model-name "$name" "$@"
}

source scripts/lib/jobs.sh
metrics=()
for row in "${rows[@]}"; do
    name="${row%%|*}"
    selected "$name" || continue
    sets=()
    for s in ${row#*|}; do sets+=(--set "$s"); done
    sets+=("${common[@]}")
    dir="$runs/$name"
    mkdir -p "$dir"
    echo "row $name: ${row#*|} ${common[*]}" > "$dir/ROW"
    job "$dir/run.log" row_run "$name" "$dir" "${sets[@]}"
    metrics+=("$name")
done
jobs_wait

for rule in bev iou; do
    files=()
    for name in "${metrics[@]}"; do files+=("$runs/$name/eval-$rule/metrics.json"); done
    [[ ${#files[@]} -gt 0 ]] &&
        "${bin[@]}" table --intervals --metrics "${files[@]}" --out "$runs/table-$rule.md" >/dev/null
done
echo "tables: $runs/table-bev.md, $runs/table-iou.md" >&2
