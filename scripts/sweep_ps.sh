#!/usr/bin/env bash
# The P_S sweep of the paper's Figure 4: one model per stale-sample ratio P_S (a second
# training seed at the values of --seed2-values), each trained at one shorter budget
# (--steps, the same for every point, with its own P_S = 0 model), its score thresholds
# chosen on the calibration logs, evaluated on the synchronized and the camera-stale-100ms
# sets (the run's reference convention: the paper's `on-time` by default); then F1 normalized
# by the P_S = 0 models' mean, as a table and a figure.
#
#   scripts/sweep_ps.sh --jobs 2             # run every missing run here, then collect
#   scripts/sweep_ps.sh --print-commands     # one command line per run (e.g. for a SLURM
#                                            # job array: sed -n "${SLURM_ARRAY_TASK_ID}p"),
#                                            # then the line that collects
#   scripts/sweep_ps.sh --collect            # only the final table and figure
#
# Options: --config <run.toml> (default configs/train/small-augmented.toml),
#          --values "0 0.0025 0.0125 0.05 0.1 0.2 0.5", --seed2-values "0 0.0125 0.1 0.5" (these
#          also at training seed 2, as ps-<P_S>-s2; "" for none), --steps 2000 (training steps
#          per run; the cosine schedule spans them), --seed N (only the runs of seed N),
#          --out <dir> (default out/sweep),
#          --bin <stalefusion binary> (default: cargo run --release),
#          --jobs N (runs N at once; 2 trains about 1.6x the runs per hour of 1 on 2 cores,
#          each run's output then goes to <out>/<run>/run.log).
# Resumable: finished runs (with eval/metrics.json) are skipped, interrupted ones resume from
# their last checkpoint. Arguments after `--` are `--set` overrides passed to `train`,
# `calibrate` and `eval`. Budget on 2 AVX-512 cores with --jobs 2: two runs of 2000 steps
# side by side take 15-23 min (machines differ), so the eleven 90-140 min.
set -euo pipefail
cd "$(dirname "$0")/.."
self=scripts/$(basename "$0")

config=configs/train/small-augmented.toml
values="0 0.0025 0.0125 0.05 0.1 0.2 0.5"
seed2_values="0 0.0125 0.1 0.5"
only_seed=""
steps=2000
out=out/sweep
mode=run
jobs_max=1
bin=()
extra=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --config) config="$2"; shift 2 ;;
        --values) values="$2"; shift 2 ;;
        --seed2-values) seed2_values="$2"; shift 2 ;;
        --steps) steps="$2"; shift 2 ;;
        --seed) only_seed="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        --bin) bin=("$2"); shift 2 ;;
        --jobs) jobs_max="$2"; shift 2 ;;
        --print-commands) mode=print; shift ;;
        --collect) mode=collect; shift ;;
        --no-collect) mode=nocollect; shift ;;
        --) shift; extra=("$@"); break ;;
        -h|--help) sed -n '2,26p' "$0"; exit 0 ;;
        *) echo "unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
done
if [[ ${#bin[@]} -eq 0 && "$mode" != print ]]; then
    bin=(cargo run --quiet --release -p stalefusion-cli --)
fi

# The runs: "<P_S> <seed>" each.
runs_list=()
for ps in $values; do runs_list+=("$ps 1"); done
for ps in $seed2_values; do
    [[ " $values " == *" $ps "* ]] && runs_list+=("$ps 2")
done
if [[ -n "$only_seed" ]]; then
    kept=()
    for r in "${runs_list[@]}"; do [[ "${r#* }" == "$only_seed" ]] && kept+=("$r"); done
    runs_list=("${kept[@]}")
fi
run_name() {
    if [[ "$2" == 1 ]]; then echo "ps-$1"; else echo "ps-$1-s$2"; fi
}

# One run: train (resuming if it was interrupted), calibrate and evaluate.
one() {
    local ps="$1" seed="$2" name dir
    name=$(run_name "$ps" "$seed")
    dir="$out/$name"
    if [[ -f "$dir/eval/metrics.json" ]]; then
        echo "$name: done, skipped" >&2
        return
    fi
    local sets=(--set "name=\"$name\"" --set "train.seed=$seed" --set "train.steps=$steps")
    if [[ "$ps" == "0" ]]; then
        sets+=(--set 'data.sample.mode={kind="synchronized"}')
    else
        sets+=(--set "data.sample.mode={kind=\"augmented\",p_s=$ps,t_j=0.1}")
    fi
    sets+=("${extra[@]}")
    if [[ ! -f "$dir/model/model.json" ]]; then
        local resume=()
        [[ -d "$dir/checkpoints" ]] && resume=(--resume)
        "${bin[@]}" train --config "$config" --out "$dir" "${sets[@]}" "${resume[@]}"
    fi
    [[ -f "$dir/model/calibration.json" ]] ||
        "${bin[@]}" calibrate --config "$config" --checkpoint "$dir" "${sets[@]}"
    "${bin[@]}" eval --config "$config" --checkpoint "$dir" --out "$dir/eval" "${sets[@]}" \
        --sets synchronized,camera-stale-100ms
}

if [[ "$mode" == print ]]; then
    tail=()
    [[ ${#extra[@]} -gt 0 ]] && tail=(-- "${extra[@]}")
    for r in "${runs_list[@]}"; do
        read -r ps seed <<< "$r"
        printf '%q' "$self"
        printf ' %q' --config "$config" --values "$ps" --seed2-values "$ps" --seed "$seed" \
            --steps "$steps" --out "$out" --no-collect "${tail[@]}"
        printf '\n'
    done
    printf '%q' "$self"
    printf ' %q' --config "$config" --values "$values" --seed2-values "$seed2_values" \
        --steps "$steps" --out "$out" --collect
    printf '\n'
    exit 0
fi

if [[ "$mode" != collect ]]; then
    source scripts/lib/jobs.sh
    for r in "${runs_list[@]}"; do
        read -r ps seed <<< "$r"
        job "$out/$(run_name "$ps" "$seed")/run.log" one "$ps" "$seed"
    done
    jobs_wait
fi
[[ "$mode" == nocollect ]] && exit 0
runs=()
for r in "${runs_list[@]}"; do
    read -r ps seed <<< "$r"
    runs+=("$out/$(run_name "$ps" "$seed")")
done
"${bin[@]}" sweep-report --runs "${runs[@]}" --out "$out"
