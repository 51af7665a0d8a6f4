#!/usr/bin/env bash
# Burn vs PyTorch, the whole detector (`small`): runs `stalefusion bench model` and its PyTorch
# twin (scripts/bench/torch_model_twin.py) on the same input batches, in pairs whose order
# alternates (Burn then PyTorch, then PyTorch then Burn: the second of a pair runs on a warmer,
# busier machine), and prints per part and phase the median times and the median of the
# per-round ratios (scripts/bench/model_compare.py).
#
#   scripts/bench/torch_model_twin.sh [--iters N] [--rounds N] [--threads N] [--bin PATH]
#
# Uses the venv of torch_twin.sh (out/bench-venv; created on first use, with SciPy for the
# twin's Hungarian matcher), the release binary target/release/stalefusion unless --bin,
# and writes out/bench/inputs (the batches, written by the first Burn run) and
# out/bench/model-round-K/{burn,torch}.json. Not part of CI; run it on a quiet machine.
set -euo pipefail
cd "$(dirname "$0")/../.."

ITERS=5
ROUNDS=3
THREADS=2
BIN=target/release/stalefusion
while [[ $# -gt 0 ]]; do
  case "$1" in
    --iters) ITERS="$2"; shift 2 ;;
    --rounds) ROUNDS="$2"; shift 2 ;;
    --threads) THREADS="$2"; shift 2 ;;
    --bin) BIN="$2"; shift 2 ;;
    *) echo "unknown option $1" >&2; exit 2 ;;
  esac
done
[[ -x "$BIN" ]] || { echo "$BIN not found: cargo build --release -p stalefusion-cli" >&2; exit 1; }

VENV=out/bench-venv
REQ=scripts/bench/requirements.txt
if ! "$VENV/bin/python" -c "import torch, scipy" 2>/dev/null; then
  python3 -m venv "$VENV"
  if ! timeout 120 "$VENV/bin/pip" install --index-url https://download.pytorch.org/whl/cpu \
      --extra-index-url https://pypi.org/simple -r "$REQ"; then
    echo "CPU index unreachable; installing from PyPI" >&2
    "$VENV/bin/pip" install -r "$REQ"
  fi
fi

export RAYON_NUM_THREADS="$THREADS"
burn() {
  "$BIN" bench model --presets small --batch 4 --iters "$ITERS" --json "$1/burn.json" \
    --export-inputs out/bench/inputs > "$1/burn.txt" 2>&1
}
torch() {
  "$VENV/bin/python" scripts/bench/torch_model_twin.py --iters "$ITERS" --threads "$THREADS" \
    --batch 4 --inputs out/bench/inputs --json "$1/torch.json" > "$1/torch.txt" 2>&1
}
dirs=()
for ((r = 1; r <= ROUNDS; r++)); do
  d="out/bench/model-round-$r"
  mkdir -p "$d"
  rm -f "$d"/*.json
  if [[ ! -f out/bench/inputs/batch4/meta.json || $((r % 2)) -eq 1 ]]; then
    echo "round $r: Burn, then PyTorch" >&2
    burn "$d"; torch "$d"
  else
    echo "round $r: PyTorch, then Burn" >&2
    torch "$d"; burn "$d"
  fi
  dirs+=("$d")
done
python3 scripts/bench/model_compare.py "${dirs[@]}"
