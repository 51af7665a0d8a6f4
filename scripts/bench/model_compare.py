#!/usr/bin/env python3
"""Burn vs PyTorch for the whole detector: reads the rounds written by torch_model_twin.sh
(`out/bench/model-round-K/{burn,torch}.json`: `stalefusion bench model --json` and
`torch_model_twin.py --json`) and prints, per part and phase, the median Burn and PyTorch
times and the median of the per-round ratios Burn / PyTorch with their range.

    python3 scripts/bench/model_compare.py out/bench/model-round-*
"""

import json
import statistics
import sys

INFER_PARTS = ["lidar", "radar", "backbone", "neck", "head", "postprocess"]
TRAIN_PARTS = ["lidar", "radar", "backbone", "neck", "head"]
PHASES = ["forward", "backward", "optimizer"]


def rows(burn, torch):
    """(name, Burn ms, PyTorch ms) of one round."""
    out = [("inference, batch 1, whole", burn["infer_s"] * 1e3, torch["infer_ms"])]
    for i, part in enumerate(INFER_PARTS):
        out.append((f"inference: {part}", burn["infer_parts_s"][i] * 1e3,
                    torch["infer_parts_ms"][part]))
    b = burn["train_batch"]
    out.append((f"training step, batch {b}, whole", burn["train_step_s"] * 1e3,
                torch["train_step_ms"]))
    for i, phase in enumerate(PHASES):
        out.append((f"training: {phase}", burn["train_parts_s"][i] * 1e3,
                    torch["train_phases_ms"][phase]))
    for i, part in enumerate(TRAIN_PARTS):
        out.append((f"training fwd + bwd alone: {part}", burn["train_by_part_s"][i] * 1e3,
                    torch["train_parts_ms"][part]))
    return out


def main(dirs):
    rounds = []
    for d in dirs:
        try:
            with open(f"{d}/burn.json") as f:
                burn = next(x for x in json.load(f) if x["preset"] == "small" and x["dt_feature"])
            with open(f"{d}/torch.json") as f:
                torch = json.load(f)
        except (OSError, StopIteration, KeyError, json.JSONDecodeError) as e:
            print(f"{d}: skipped ({e!r})", file=sys.stderr)
            continue
        rounds.append(rows(burn, torch))
    if not rounds:
        sys.exit("no complete round")
    print(f"{len(rounds)} rounds; medians; ratio = Burn / PyTorch (median of the per-round "
          "ratios, range)\n")
    print("| what | Burn (ms) | PyTorch (ms) | Burn / PyTorch |")
    print("|---|---:|---:|---:|")
    for k, (name, _, _) in enumerate(rounds[0]):
        b = [r[k][1] for r in rounds]
        t = [r[k][2] for r in rounds]
        ratios = [x / y for x, y in zip(b, t) if y > 0]
        ratio = (f"**{statistics.median(ratios):.2f}** ({min(ratios):.2f}-{max(ratios):.2f})"
                 if ratios else "-")
        print(f"| {name} | {statistics.median(b):.1f} | {statistics.median(t):.1f} | {ratio} |")


if __name__ == "__main__":
    main(sys.argv[1:])
