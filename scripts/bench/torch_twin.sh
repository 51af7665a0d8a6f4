#!/usr/bin/env bash
# Burn vs PyTorch, layer by layer: runs the PyTorch twin (scripts/bench/torch_twin.py) and
# `stalefusion bench layers` on the same shapes, back to back, and prints Burn ms, PyTorch ms
# and their ratio per case (3x3 conv, batch norm, SiLU, deformable attention, YOLOX backbone).
#
#   scripts/bench/torch_twin.sh [--iters N] [--rounds N] [--batch N] [--threads N]
#
# Creates a venv with CPU PyTorch under out/bench-venv on first use (download.pytorch.org's CPU
# index first, else PyPI), then runs --rounds pairs (PyTorch then Burn) and prints each pair's
# table and the median ratio over the pairs: on a shared machine one pair can catch a burst
# of load that the other missed. Writes out/bench/round-K/{torch,burn}.json and copies the
# last pair to out/bench/{torch,burn}.json. Not part of CI.
set -euo pipefail
cd "$(dirname "$0")/../.."

ITERS=5
ROUNDS=3
BATCH=4
THREADS=2
while [[ $# -gt 0 ]]; do
  case "$1" in
    --iters) ITERS="$2"; shift 2 ;;
    --rounds) ROUNDS="$2"; shift 2 ;;
    --batch) BATCH="$2"; shift 2 ;;
    --threads) THREADS="$2"; shift 2 ;;
    *) echo "unknown option $1" >&2; exit 2 ;;
  esac
done

VENV=out/bench-venv
REQ=scripts/bench/requirements.txt
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  python3 -m venv "$VENV"
  # The CPU-only wheels are far smaller than PyPI's (which pull the CUDA libraries).
  if ! timeout 120 "$VENV/bin/pip" install --index-url https://download.pytorch.org/whl/cpu -r "$REQ"; then
    echo "CPU index unreachable; installing torch from PyPI" >&2
    "$VENV/bin/pip" install -r "$REQ"
  fi
fi

cargo build --release -p stalefusion-cli
# Same thread count on both sides: rayon (Burn's flex backend) reads RAYON_NUM_THREADS.
export RAYON_NUM_THREADS="$THREADS"
dirs=()
for ((k = 1; k <= ROUNDS; k++)); do
  dir="out/bench/round-$k"
  mkdir -p "$dir"
  dirs+=("$dir")
  echo "== round $k of $ROUNDS =="
  "$VENV/bin/python" scripts/bench/torch_twin.py --iters "$ITERS" --batch "$BATCH" \
    --threads "$THREADS" --json "$dir/torch.json"
  target/release/stalefusion bench layers --iters "$ITERS" --batch "$BATCH" \
    --json "$dir/burn.json" --compare "$dir/torch.json"
done
cp "$dir/torch.json" out/bench/torch.json
cp "$dir/burn.json" out/bench/burn.json
"$VENV/bin/python" scripts/bench/torch_twin.py --summarize "${dirs[@]}"
