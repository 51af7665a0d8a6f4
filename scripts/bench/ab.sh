#!/usr/bin/env bash
# Before/after timing of the whole detector at two commits, side by side on this machine.
#
#   scripts/bench/ab.sh <rev-a> <rev-b> [rounds] [bench model options...]
#   scripts/bench/ab.sh HEAD~3 HEAD 5 --presets small --batch 4 --iters 3
#
# Builds `stalefusion` at each revision in a temporary git worktree (target/ab/src-<sha>; the
# binary is kept as target/ab/bin-<sha> for the next comparison), with the
# workspace's own target directory (AB_TARGET_DIR to change it) so that Burn and the other
# dependencies are not compiled again, then runs `bench model --json` as A B, B A, A B, ...
# for `rounds` rounds, so that both see the same machine state, and prints for each preset
# the median of the per-round ratios B/A of the training step and of inference at batch 1,
# with their min and max (below 1: B is faster). Raw figures: target/ab/results.jsonl.
set -euo pipefail
cd "$(dirname "$0")/../.."
if [[ $# -lt 2 ]]; then
    sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
rev_a=$1
rev_b=$2
shift 2
rounds=5
if [[ $# -gt 0 && $1 =~ ^[0-9]+$ ]]; then
    rounds=$1
    shift
fi
bench_args=("$@")
[[ ${#bench_args[@]} -gt 0 ]] || bench_args=(--presets small --iters 3)

root=target/ab
mkdir -p "$root"
export CARGO_TARGET_DIR="${AB_TARGET_DIR:-$PWD/target}" CARGO_INCREMENTAL=0
build() { # rev -> path of its binary
    local rev=$1 sha dir
    sha=$(git rev-parse --short=10 "$rev^{commit}")
    dir=$root/src-$sha
    if [[ ! -x $root/bin-$sha ]]; then
        [[ -d $dir ]] || git worktree add --detach --force "$dir" "$sha" >/dev/null
        (cd "$dir" && cargo build --release -p stalefusion-cli >&2)
        cp "$CARGO_TARGET_DIR/release/stalefusion" "$root/bin-$sha"
        git worktree remove --force "$dir"
    fi
    echo "$root/bin-$sha"
}
# The worktree builds write the shared target's release binary; put this checkout's back after.
main_bin="$CARGO_TARGET_DIR/release/stalefusion"
if [[ -x $main_bin ]]; then
    cp -p "$main_bin" "$root/main-bin.keep"
    trap 'mv -f "$root/main-bin.keep" "$main_bin"' EXIT
fi
bin_a=$(build "$rev_a")
bin_b=$(build "$rev_b")
echo "A = $rev_a ($bin_a), B = $rev_b ($bin_b), $rounds rounds of: bench model ${bench_args[*]}" >&2

results=$root/results.jsonl
: >"$results"
for ((r = 1; r <= rounds; r++)); do
    # A B, then B A: the order of a pair biases it (a run right after another measured the same
    # binary 6-15 % slower), so alternating cancels that over rounds.
    order=(a b)
    ((r % 2 == 0)) && order=(b a)
    for side in "${order[@]}"; do
        bin=$bin_a
        [[ $side == b ]] && bin=$bin_b
        "$bin" bench model "${bench_args[@]}" --json "$root/round.json" >/dev/null
        python3 -c 'import json,sys; [print(json.dumps({"round": int(sys.argv[2]), "side": sys.argv[3], **f})) for f in json.load(open(sys.argv[1]))]' \
            "$root/round.json" "$r" "$side" >>"$results"
    done
    echo "round $r/$rounds done" >&2
done

python3 - "$results" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
presets = sorted({r["preset"] for r in rows})
print(f"{'preset':<10} {'figure':<22} {'A median':>10} {'B median':>10} {'B/A median':>11} {'min':>6} {'max':>6}")
for p in presets:
    for key, name in [("train_step_s", "training step (s)"), ("infer_s", "inference b=1 (s)")]:
        by_round = {}
        for r in rows:
            if r["preset"] == p:
                by_round.setdefault(r["round"], {})[r["side"]] = r[key]
        ratios = [v["b"] / v["a"] for v in by_round.values() if "a" in v and "b" in v]
        a = statistics.median(v["a"] for v in by_round.values())
        b = statistics.median(v["b"] for v in by_round.values())
        print(f"{p:<10} {name:<22} {a:>10.4f} {b:>10.4f} {statistics.median(ratios):>11.3f} "
              f"{min(ratios):>6.3f} {max(ratios):>6.3f}")
PY
