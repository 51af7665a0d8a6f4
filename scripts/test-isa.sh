#!/usr/bin/env bash
# Runs the tests whose float path depends on the kernels' instruction set again, with the
# kernels capped (STALEFUSION_ISA) at each instruction set named, so that one machine proves the
# paths its CPU would not pick by itself: the kernels' unit tests (every version against the
# composed ops), the fused-op tests of the LiDAR PFN, the fusion neck and the deformable
# attention, and the detector's learning test.
#
#   scripts/test-isa.sh [--release] [--features FEATURES] [ISA ...] [-- TEST-ARGS ...]
#
# ISA: best, avx2 or baseline (default: avx2 and baseline, or baseline alone on a CPU without
# AVX-512, whose uncapped run is its AVX2 path); TEST-ARGS go to every test executable (e.g.
# `-- --nocapture`).
#
# Runs the executables `cargo test --workspace [--release] [--features FEATURES]` builds, so after
# that command (given the same options) it compiles nothing; a `cargo test -p ...` selection, or
# other features, would resolve Burn's features anew and rebuild it.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo_args=()
while [[ "${1:-}" == "--release" || "${1:-}" == "--features" ]]; do
    if [[ "$1" == "--release" ]]; then
        cargo_args+=(--release)
        shift
    else
        [[ $# -ge 2 ]] || { echo "--features needs a value" >&2; exit 2; }
        cargo_args+=(--features "$2")
        shift 2
    fi
done
isas=()
while [[ $# -gt 0 && "$1" != "--" ]]; do
    isas+=("$1")
    shift
done
[[ "${1:-}" == "--" ]] && shift
if [[ ${#isas[@]} -eq 0 ]]; then
    isas=(baseline)
    # By default AVX2 only where it is not what the uncapped `cargo test` already ran.
    if grep -qw avx512f /proc/cpuinfo 2>/dev/null; then
        isas=(avx2 baseline)
    else
        echo "this CPU has no AVX-512: the uncapped tests ran its best path; capping at baseline only"
    fi
fi

# (target name, kind) of the test executables to rerun.
mapfile -t runs < <(cargo test --workspace "${cargo_args[@]}" --no-run --message-format=json |
    python3 -c '
import json, sys
want = {("stalefusion_kernels", "lib"), ("stalefusion_pillars", "lib"),
        ("stalefusion_fusion", "lib"), ("deform_attn", "test"), ("overfit", "test")}
found = {}
for line in sys.stdin:
    try:
        msg = json.loads(line)
    except ValueError:
        continue
    exe = msg.get("executable")
    target = msg.get("target") or {}
    for kind in target.get("kind", []):
        if exe and (target.get("name"), kind) in want:
            # Run where cargo test runs it: in the package directory.
            pkg = msg["manifest_path"].rsplit("/", 1)[0]
            found[(target["name"], kind)] = f"{pkg}\t{exe}"
missing = sorted(want - set(found))
if missing:
    sys.exit(f"test executables not found: {missing}")
for key in sorted(found):
    print(found[key])
')

for isa in "${isas[@]}"; do
    for run in "${runs[@]}"; do
        dir="${run%%$'\t'*}"
        exe="${run#*$'\t'}"
        echo "== STALEFUSION_ISA=$isa $(basename "$exe")"
        (cd "$dir" && STALEFUSION_ISA="$isa" "$exe" "$@")
    done
done
