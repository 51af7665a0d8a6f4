#!/usr/bin/env python3
"""PyTorch twin of `stalefusion bench layers`: the same cases on the same shapes.

Cases: 3x3 conv forward / backward (stride 1 and 2), training-mode batch norm and SiLU
(forward, forward + backward), batch norm + SiLU (nn.BatchNorm2d: training forward + backward,
eval-mode forward), multi-scale deformable attention (pure-PyTorch grid_sample
formulation), and a YOLOX-PAFPN backbone that mirrors crates/yolox layer for layer
(inference and one AdamW training step). Writes medians (ms) as JSON that
`stalefusion bench layers --compare FILE` reads (Burn's `X_kernels` cases, the project's own
kernels, are compared with the case `X` here); prints the YOLOX parameter count, which must
equal the Rust side's.

Run (CPU PyTorch in out/bench-venv, see torch_twin.sh, which also runs the Burn side):
    out/bench-venv/bin/python scripts/bench/torch_twin.py --iters 5 --json out/bench/torch.json
    out/bench-venv/bin/python scripts/bench/torch_twin.py --summarize out/bench/round-*
"""

import argparse
import json
import math
import os
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

# Keep in step with crates/bench/src/layers.rs.
LAYER_CHANNELS = 64
LAYER_HW = (96, 192)
BN_EPSILON = 1e-3
BN_MOMENTUM = 0.03
KERNELS_SUFFIX = "_kernels"
DEFORM_BATCH = 2
DEFORM_HEADS = 8
DEFORM_CHANNELS = 32
DEFORM_POINTS = 4
DEFORM_LEVELS = [[32, 64], [16, 32], [8, 16]]
LEARNING_RATE = 1e-3


# --- YOLOX-PAFPN, mirroring crates/yolox/src/{blocks,bottleneck,darknet,pafpn}.rs -----------


class BaseConv(nn.Module):
    """conv k x k (no bias, padding (k-1)/2) -> BN(eps 1e-3, momentum 0.03) -> SiLU."""

    def __init__(self, cin, cout, k, stride=1, groups=1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, (k - 1) // 2, groups=groups, bias=False)
        self.norm = nn.BatchNorm2d(cout, eps=1e-3, momentum=0.03)
        self.act = nn.SiLU()

    def forward(self, x):
        return self.act(self.norm(self.conv(x)))


class SpatialConv(nn.Module):
    """A dense k x k BaseConv, or depthwise k x k BaseConv then pointwise 1x1 BaseConv."""

    def __init__(self, cin, cout, k, stride=1, depthwise=False):
        super().__init__()
        self.depthwise = BaseConv(cin, cin, k, stride, groups=cin) if depthwise else None
        self.conv = BaseConv(cin, cout, 1) if depthwise else BaseConv(cin, cout, k, stride)

    def forward(self, x):
        if self.depthwise is not None:
            x = self.depthwise(x)
        return self.conv(x)


class Bottleneck(nn.Module):
    def __init__(self, cin, cout, shortcut=True, expansion=0.5, depthwise=False):
        super().__init__()
        hidden = int(cout * expansion)
        self.conv1 = BaseConv(cin, hidden, 1)
        self.conv2 = SpatialConv(hidden, cout, 3, depthwise=depthwise)
        self.shortcut = shortcut and cin == cout

    def forward(self, x):
        y = self.conv2(self.conv1(x))
        return y + x if self.shortcut else y


class CspLayer(nn.Module):
    """conv3(cat[blocks(conv1(x)), conv2(x)]), bottlenecks of width cout/2, expansion 1."""

    def __init__(self, cin, cout, depth, shortcut=True, expansion=0.5, depthwise=False):
        super().__init__()
        hidden = int(cout * expansion)
        self.conv1 = BaseConv(cin, hidden, 1)
        self.conv2 = BaseConv(cin, hidden, 1)
        self.conv3 = BaseConv(2 * hidden, cout, 1)
        self.blocks = nn.Sequential(
            *[Bottleneck(hidden, hidden, shortcut, 1.0, depthwise) for _ in range(depth)]
        )

    def forward(self, x):
        main = self.blocks(self.conv1(x))
        return self.conv3(torch.cat([main, self.conv2(x)], 1))


class SppBottleneck(nn.Module):
    def __init__(self, cin, cout, kernel_sizes=(5, 9, 13)):
        super().__init__()
        hidden = cin // 2
        self.conv1 = BaseConv(cin, hidden, 1)
        self.pools = nn.ModuleList([nn.MaxPool2d(k, 1, k // 2) for k in kernel_sizes])
        self.conv2 = BaseConv(hidden * (len(kernel_sizes) + 1), cout, 1)

    def forward(self, x):
        h = self.conv1(x)
        return self.conv2(torch.cat([h] + [pool(h) for pool in self.pools], 1))


class Focus(nn.Module):
    """Space-to-depth in the order top-left, bottom-left, top-right, bottom-right; 3x3 conv."""

    def __init__(self, cin, cout):
        super().__init__()
        self.conv = BaseConv(4 * cin, cout, 3)

    def forward(self, x):
        z = torch.cat(
            [x[..., ::2, ::2], x[..., 1::2, ::2], x[..., ::2, 1::2], x[..., 1::2, 1::2]], 1
        )
        return self.conv(z)


def dark_stage(cin, cout, depth, spp, depthwise):
    layers = [SpatialConv(cin, cout, 3, 2, depthwise)]
    if spp:
        layers.append(SppBottleneck(cout, cout))
    layers.append(CspLayer(cout, cout, depth, shortcut=not spp, depthwise=depthwise))
    return nn.Sequential(*layers)


def repeats(depth):
    # Rust's f64::round (half away from zero), not Python's banker's rounding.
    return max(int(math.floor(3.0 * depth + 0.5)), 1)


class Yolox(nn.Module):
    def __init__(self, depth, width, depthwise, in_channels=3):
        super().__init__()
        base, n, dw = int(64 * width), repeats(depth), depthwise
        self.stem = Focus(in_channels, base)
        self.dark2 = dark_stage(base, 2 * base, n, False, dw)
        self.dark3 = dark_stage(2 * base, 4 * base, 3 * n, False, dw)
        self.dark4 = dark_stage(4 * base, 8 * base, 3 * n, False, dw)
        self.dark5 = dark_stage(8 * base, 16 * base, n, True, dw)
        c3, c4, c5 = (int(c * width) for c in (256, 512, 1024))
        assert (c3, c4, c5) == (4 * base, 8 * base, 16 * base), "width gives mismatched channels"

        def csp(cin, cout):
            return CspLayer(cin, cout, n, shortcut=False, depthwise=dw)

        self.lateral5 = BaseConv(c5, c4, 1)
        self.csp_p4 = csp(2 * c4, c4)
        self.reduce4 = BaseConv(c4, c3, 1)
        self.csp_p3 = csp(2 * c3, c3)
        self.down3 = SpatialConv(c3, c3, 3, 2, dw)
        self.csp_n3 = csp(2 * c3, c4)
        self.down4 = SpatialConv(c4, c4, 3, 2, dw)
        self.csp_n4 = csp(2 * c4, c5)

    def forward(self, image):
        x = self.dark2(self.stem(image))
        d3 = self.dark3(x)
        d4 = self.dark4(d3)
        d5 = self.dark5(d4)
        up = lambda t: F.interpolate(t, scale_factor=2, mode="nearest")  # noqa: E731
        t5 = self.lateral5(d5)
        t4 = self.reduce4(self.csp_p4(torch.cat([up(t5), d4], 1)))
        s8 = self.csp_p3(torch.cat([up(t4), d3], 1))
        s16 = self.csp_n3(torch.cat([self.down3(s8), t4], 1))
        s32 = self.csp_n4(torch.cat([self.down4(s16), t5], 1))
        return s8, s16, s32


# --- Multi-scale deformable attention, pure PyTorch ------------------------------------------


def ms_deform_attn(value, shapes, loc, attn):
    """value [B, S, M, C], loc [B, Q, M, L, P, 2] in 0..1, attn [B, Q, M, L, P] -> [B, Q, M*C].

    One grid_sample per level (bilinear, zero padding, align_corners False), weighted sum.
    """
    b, _, m, c = value.shape
    _, q, _, levels, points, _ = loc.shape
    per_level = value.split([h * w for h, w in shapes], dim=1)
    grid = 2.0 * loc - 1.0  # grid_sample wants -1..1
    sampled = []
    for lvl, (h, w) in enumerate(shapes):
        v = per_level[lvl].flatten(2).transpose(1, 2).reshape(b * m, c, h, w)
        g = grid[:, :, :, lvl].transpose(1, 2).flatten(0, 1)  # [B*M, Q, P, 2]
        sampled.append(
            F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        )
    weights = attn.transpose(1, 2).reshape(b * m, 1, q, levels * points)
    out = (torch.stack(sampled, dim=-2).flatten(-2) * weights).sum(-1)  # [B*M, C, Q]
    return out.view(b, m * c, q).transpose(1, 2).contiguous()


# --- Timing ----------------------------------------------------------------------------------


def uniform(shape, lo, hi, requires_grad=False):
    return (torch.rand(shape) * (hi - lo) + lo).requires_grad_(requires_grad)


def timed(fn):
    t = time.perf_counter()
    fn()  # CPU PyTorch is synchronous: the work is done when fn returns
    return time.perf_counter() - t


class Runner:
    def __init__(self, args):
        self.args = args
        self.records = []

    def wanted(self, case):
        return not self.args.cases or any(case.startswith(c) for c in self.args.cases)

    def case(self, name, shape, step):
        """step() returns its own elapsed seconds (set-up such as a forward left out)."""
        if not self.wanted(name):
            return
        print(f"measuring {name} ...", flush=True)
        for _ in range(self.args.warmup):
            step()
        times = sorted(step() for _ in range(max(self.args.iters, 1)))
        self.records.append(
            {
                "case": name,
                "shape": shape,
                # Upper median, as the Rust side (v[len / 2]).
                "median_ms": 1e3 * times[len(times) // 2],
                "min_ms": 1e3 * times[0],
                "iters": len(times),
            }
        )


def layer_cases(run, b):
    c, (h, w) = LAYER_CHANNELS, LAYER_HW
    x = uniform((b, c, h, w), -1.0, 1.0)
    for stride in (1, 2):
        weight = uniform((c, c, 3, 3), -0.05, 0.05)
        shape = f"[{b}, {c}, {h}, {w}] -> {c}, 3x3, stride {stride}, no bias"

        def fwd():
            with torch.no_grad():
                return timed(lambda: F.conv2d(x, weight, None, stride, 1))

        run.case(f"conv3x3_s{stride}_fwd", shape, fwd)
        xg, wg = x.detach().requires_grad_(), weight.detach().requires_grad_()

        def bwd():
            loss = F.conv2d(xg, wg, None, stride, 1).sum()
            return timed(lambda: torch.autograd.grad(loss, [xg, wg]))

        run.case(
            f"conv3x3_s{stride}_bwd",
            f"{shape}; grads of input and weight (forward untimed)",
            bwd,
        )

    gamma, beta = uniform((c,), 0.5, 1.5), uniform((c,), -0.5, 0.5)
    shape = f"[{b}, {c}, {h}, {w}], training mode, eps {BN_EPSILON}"

    def bn(x, g, bt):
        return F.batch_norm(x, None, None, g, bt, training=True, eps=BN_EPSILON)

    def bn_fwd():
        with torch.no_grad():
            return timed(lambda: bn(x, gamma, beta))

    run.case("batchnorm_fwd", shape, bn_fwd)
    xg = x.detach().requires_grad_()
    gg, bg = gamma.detach().requires_grad_(), beta.detach().requires_grad_()
    run.case(
        "batchnorm_fwd_bwd",
        f"{shape}; grads of input, gamma, beta",
        lambda: timed(lambda: torch.autograd.grad(bn(xg, gg, bg).sum(), [xg, gg, bg])),
    )

    # Batch norm + SiLU, as every YOLOX BaseConv (Burn: composed ops and its fused kernel).
    norm = nn.BatchNorm2d(c, eps=BN_EPSILON, momentum=BN_MOMENTUM).train()
    run.case(
        "batchnorm_silu_fwd_bwd",
        f"[{b}, {c}, {h}, {w}], training mode, eps {BN_EPSILON}, momentum {BN_MOMENTUM}; "
        "nn.BatchNorm2d + F.silu; grads of input, gamma, beta",
        lambda: timed(
            lambda: torch.autograd.grad(
                F.silu(norm(xg)).sum(), [xg, norm.weight, norm.bias]
            )
        ),
    )
    norm_eval = nn.BatchNorm2d(c, eps=BN_EPSILON, momentum=BN_MOMENTUM).eval()

    def bn_silu_eval():
        with torch.no_grad():
            return timed(lambda: F.silu(norm_eval(x)))

    run.case(
        "batchnorm_silu_fwd_eval",
        f"[{b}, {c}, {h}, {w}], eval mode (running statistics), eps {BN_EPSILON}; "
        "nn.BatchNorm2d + F.silu",
        bn_silu_eval,
    )

    shape = f"[{b}, {c}, {h}, {w}]"

    def silu_fwd():
        with torch.no_grad():
            return timed(lambda: F.silu(x))

    run.case("silu_fwd", shape, silu_fwd)
    run.case(
        "silu_fwd_bwd",
        f"{shape}; grad of input",
        lambda: timed(lambda: torch.autograd.grad(F.silu(xg).sum(), [xg])),
    )


def deform_cases(run):
    b, m, ch, p = DEFORM_BATCH, DEFORM_HEADS, DEFORM_CHANNELS, DEFORM_POINTS
    s = sum(h * w for h, w in DEFORM_LEVELS)
    q, lv = s, len(DEFORM_LEVELS)
    value = uniform((b, s, m, ch), -1.0, 1.0)
    loc = uniform((b, q, m, lv, p, 2), -0.05, 1.05)
    attn = uniform((b, q, m, lv, p), 0.0, 2.0 / (lv * p))
    shape = f"B {b}, {m} heads x {ch} ch, {q} queries, levels {DEFORM_LEVELS} x {p} points"

    def fwd():
        with torch.no_grad():
            return timed(lambda: ms_deform_attn(value, DEFORM_LEVELS, loc, attn))

    run.case("deform_attn_fwd", shape + " (grid_sample)", fwd)
    vg, lg, ag = (t.detach().requires_grad_() for t in (value, loc, attn))
    run.case(
        "deform_attn_fwd_bwd",
        f"{shape} (grid_sample); grads of value, locations, weights",
        lambda: timed(
            lambda: torch.autograd.grad(
                ms_deform_attn(vg, DEFORM_LEVELS, lg, ag).sum(), [vg, lg, ag]
            )
        ),
    )


def yolox_cases(run, args, words):
    w, h = args.image
    x = uniform((args.batch, 3, h, w), 0.0, 1.0)
    model = Yolox(args.yolox_depth, args.yolox_width, args.depthwise).eval()

    def fwd():
        with torch.no_grad():
            return timed(lambda: model(x))

    run.case("yolox_fwd", f"{words}, eval mode", fwd)

    model = Yolox(args.yolox_depth, args.yolox_width, args.depthwise).train()
    # Burn's AdamW defaults (eps 1e-5, weight decay 1e-4), so both optimizers do the same work.
    optim = torch.optim.AdamW(
        model.parameters(), lr=LEARNING_RATE, betas=(0.9, 0.999), eps=1e-5, weight_decay=1e-4
    )

    def train_step():
        optim.zero_grad(set_to_none=True)
        loss = sum(o.mean() for o in model(x))
        loss.backward()
        optim.step()

    run.case(
        "yolox_train_step",
        f"{words}; loss = sum of the 3 outputs' means, backward, AdamW",
        lambda: timed(train_step),
    )


def summarize(dirs):
    """Median over rounds of Burn/PyTorch per case; each dir holds one round's burn.json and
    torch.json (written back to back, so both saw about the same machine load)."""
    rounds = []
    for d in dirs:
        pair = {}
        for name in ("burn", "torch"):
            path = os.path.join(d, f"{name}.json")
            try:
                with open(path) as f:
                    pair[name] = {r["case"]: r for r in json.load(f)["records"]}
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise SystemExit(f"{path}: not a layer report: {e}")
        rounds.append(pair)
    print(f"\nMedians over {len(rounds)} back-to-back rounds (ms; ratio = Burn / PyTorch, "
          "median of the per-round ratios)\n")
    print("| case | Burn | PyTorch | ratio | per-round ratios |\n|---|---:|---:|---:|---|")
    def twin_of(rec, torch_cases):
        # As the Rust side's `twin_record`: the twin's name, else a `_kernels` case's plain one.
        twin = rec.get("twin") or rec["case"]
        if twin not in torch_cases and twin.endswith(KERNELS_SUFFIX):
            return twin[: -len(KERNELS_SUFFIX)]
        return twin

    for case, rec in rounds[0]["burn"].items():
        pairs = [(r["burn"][case]["median_ms"], r["torch"][twin]["median_ms"])
                 for r in rounds if case in r["burn"]
                 for twin in [twin_of(r["burn"][case], r["torch"])] if twin in r["torch"]]
        if not pairs:
            print(f"| {case} | {rec['median_ms']:.2f} | - | - | |")
            continue
        ratios = [b / t for b, t in pairs]
        med = lambda v: sorted(v)[len(v) // 2]  # noqa: E731  (upper median, as elsewhere)
        print(f"| {case} | {med([b for b, _ in pairs]):.2f} | {med([t for _, t in pairs]):.2f} "
              f"| {med(ratios):.2f} | {', '.join(f'{r:.2f}' for r in ratios)} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--summarize", nargs="+", metavar="DIR",
                    help="only print the per-case median ratio over rounds in these dirs")
    ap.add_argument("--iters", type=int, default=5, help="timed repetitions (median reported)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed repetitions first")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--json", help="write the records here")
    ap.add_argument("--cases", type=lambda s: s.split(","), default=[], help="name prefixes")
    # The `small` preset's backbone (YOLOX-nano) on the default rig's 384x192 camera.
    ap.add_argument("--yolox-depth", type=float, default=0.33)
    ap.add_argument("--yolox-width", type=float, default=0.25)
    ap.add_argument("--depthwise", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument(
        "--image", type=lambda s: tuple(int(v) for v in s.split("x")), default=(384, 192),
        help="W x H, e.g. 384x192",
    )
    args = ap.parse_args()
    if args.summarize:
        summarize(args.summarize)
        return

    torch.set_num_threads(args.threads)
    torch.manual_seed(1)
    run = Runner(args)
    w, h = args.image
    words = (
        f"YOLOX depth {args.yolox_depth}, width {args.yolox_width}, depthwise "
        f"{str(args.depthwise).lower()}, image [{args.batch}, 3, {h}, {w}]"
    )
    params = sum(p.numel() for p in Yolox(args.yolox_depth, args.yolox_width, args.depthwise)
                 .parameters() if p.requires_grad)
    print(f"PyTorch {torch.__version__}, {torch.get_num_threads()} threads; {words}; "
          f"YOLOX trainable parameters: {params}", flush=True)

    layer_cases(run, args.batch)
    deform_cases(run)
    if run.wanted("yolox_fwd") or run.wanted("yolox_train_step"):
        yolox_cases(run, args, words)

    print("\n| case | shape | median (ms) | min (ms) | iters |\n|---|---|---:|---:|---:|")
    for r in run.records:
        print(f"| {r['case']} | {r['shape']} | {r['median_ms']:.2f} | {r['min_ms']:.2f} "
              f"| {r['iters']} |")
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        report = {
            "framework": "pytorch",
            "version": torch.__version__,
            "device": "cpu",
            "threads": torch.get_num_threads(),
            "yolox_params": params,
            "yolox": words,
            "records": run.records,
        }
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
