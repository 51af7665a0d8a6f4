#!/usr/bin/env python3
"""PyTorch twin of the whole stalefusion detector, `small` preset (`configs/model/small.toml`),
for a Burn vs PyTorch speed comparison on the same CPU, the same shapes and the same
parameter counts.

It mirrors the Rust crates part by part, in the detector's order (`crates/detector/src/model.rs`):
- lidar, radar: the perspective-view PointPillars encoders of `crates/pillars` (PFN layers over
  the real points only, masked max per pillar, the stride-8 grid);
- backbone: YOLOX-Nano PAFPN of `crates/yolox` (imported from `torch_twin.py`, 807,392
  trainable parameters);
- neck: dynamic fusion + FPN of `crates/fusion`;
- head: the DINO head of `crates/dino` (input projections, deformable encoder, mixed query
  selection, contrastive denoising, deformable decoder with look-forward-twice refinement, the
  2D / 3D box heads with the per-layer LiDAR depth read, the Hungarian matcher via
  `scipy.optimize.linear_sum_assignment`, the set criterion and the post-processing);
- the dense auxiliary heads of `crates/detector/src/dense.rs` (training only) and the
  training-time modality dropout of `crates/fusion/src/dropout.rs`.
Multi-scale deformable attention is the pure-PyTorch `F.grid_sample` formulation of
`torch_twin.py` (PyTorch has no built-in op for it).

Inputs: the batches the Rust bench uses (`--inputs DIR`, default `out/bench/inputs`, with
`batch1/` for inference and `batch<B>/` for training: `meta.json` plus one raw little-endian
file per tensor), or random inputs of the same shapes (`--synthetic`, or when a batch is
missing; see `synthetic_batch` for the defaults).

Measures (CPU, f32, `--threads`, medians over `--iters` runs after one warm-up): parameters per
part (beside the Rust counts of `DIR/params.json` when present), inference at batch 1 per part
and whole (post-processing included), the AdamW training step at `--batch` (forward + losses
with matching, backward, optimizer) and each part's training forward + backward alone.

Run (CPU PyTorch and SciPy in out/bench-venv, see torch_twin.sh):
    out/bench-venv/bin/python scripts/bench/torch_model_twin.py --iters 5 \
        --json out/bench/torch_model.json
"""

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_twin import Yolox, ms_deform_attn  # noqa: E402  (the backbone and MSDA twins)

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

# --- The `small` preset, resolved as crates/detector/src/config.rs does ----------------------

# configs/model/small.toml
MODALITY_DROPOUT = 0.2
LIDAR_WIDTHS = [32]
RADAR_WIDTHS = [16]
YOLOX_DEPTH, YOLOX_WIDTH, YOLOX_DEPTHWISE = 0.33, 0.25, True  # "nano", crates/yolox/src/config.rs
FUSED_CHANNELS = 64
D_MODEL = 64  # also the FPN's output channels
NUM_HEADS = 8
NUM_POINTS = 4
NUM_LEVELS = 4
NUM_INPUT_LEVELS = 3  # the FPN's strides 8, 16, 32 (config.rs `num_input_levels: 3`)
ENC_LAYERS = 2
DEC_LAYERS = 3
FFN_DIM = 256
NUM_QUERIES = 100
DN_NUMBER = 50
NORM_GROUPS = 16
DEPTH_PER_LAYER = True
TOP_K = 100
SCORE_THRESHOLD = 0.3
# Defaults of the sections small.toml leaves out: DinoHeadConfig (crates/dino/src/head.rs),
# PostprocessConfig (postprocess.rs), CriterionConfig / MatcherConfig (criterion/mod.rs,
# matcher.rs), DenseAuxConfig (crates/detector/src/dense.rs).
NUM_CLASSES = 3  # Car, Cyc, Ped (stalefusion_geom::Class::ALL)
LABEL_NOISE_RATIO = 0.5
BOX_NOISE_SCALE = 1.0
DEPTH_PRIOR_M = 40.0  # center3d = "reference", depth_from_points = true
NMS_RADIUS_M = [2.0, 1.5, 1.5]
WEIGHT_CLASS, WEIGHT_BBOX, WEIGHT_GIOU, WEIGHT_3D = 1.0, 5.0, 2.0, 1.0
COST_CLASS, COST_BBOX, COST_GIOU = 2.0, 5.0, 2.0  # cost_3d = 0: 2D matching only
FOCAL_ALPHA, FOCAL_GAMMA = 0.25, 2.0
DENSE_FUSED_WEIGHT = DENSE_CAMERA_WEIGHT = 1.0
DENSE_HIDDEN = 64
# crates/data/src/config.rs: point features (dt last, dropped by the ablation), the five pillar
# augmentations and the fixed per-feature input scale.
LIDAR_FEATURES = ["x", "y", "z", "intensity", "range", "dt"]
RADAR_FEATURES = ["x", "y", "z", "rcs", "snr", "doppler", "doppler_interval", "dt"]
PILLAR_EXTRA_FEATURES = ["dx_mean", "dy_mean", "dz_mean", "du_cell", "dv_cell"]
LIDAR_DEPTH_FEATURE = 2  # crates/detector/src/model.rs: the `z` column
STRIDE = 8
# Burn's layer defaults (burn-nn 0.22) where the Rust code keeps them.
BURN_BN_EPS, BURN_BN_MOMENTUM = 1e-5, 0.1
PFN_BN_EPS, PFN_BN_MOMENTUM = 1e-3, 0.01  # crates/pillars/src/pfn.rs
# crates/dino: position.rs, query_selection.rs, box3d.rs, pfn.rs, dense.rs
PIXEL_TEMPERATURE = 20.0
BOX_TEMPERATURE = 10_000.0
INVERSE_SIGMOID_EPS = 1e-5
PROPOSAL_SIZE = 0.05
PROPOSAL_VALID = 0.01
PRIOR_PROB = 0.01
BOX3_ENCODED = 11
VELOCITY_SCALE = 10.0
MIN_DEPTH = 0.05
MIN_SIZE = 0.01
PAD_VALUE = -1.0e9
HEAT_BIAS = -2.19
DENSE_REG = 5
F32_MAX = float(np.finfo(np.float32).max)
# crates/bench/src/model.rs: AdamWConfig::new() (betas 0.9 / 0.999, eps 1e-5, weight decay
# 1e-4) at lr 1e-4.
LEARNING_RATE = 1e-4
DN_SEED_XOR = 0x9E37_79B9_7F4A_7C15  # model.rs `Detector::loss`


def point_feature_scale(name):
    """crates/data/src/config.rs `point_feature_scale`."""
    return {
        "x": 0.1, "y": 0.1, "z": 1 / 40, "range": 1 / 40, "dt": 10.0,
        "rcs": 0.1, "snr": 0.1, "doppler": 0.1, "doppler_interval": 0.1,
        "du_cell": 0.25, "dv_cell": 0.25,
    }.get(name, 1.0)


def point_feature_scales(base, features):
    """config.rs `point_feature_scales`: only trailing point features (dt) may be missing."""
    own = features - len(PILLAR_EXTRA_FEATURES)
    assert 0 <= own <= len(base), f"{features} pillar features do not fit {base}"
    return [point_feature_scale(n) for n in base[:own] + PILLAR_EXTRA_FEATURES]


def trainable(module):
    """As stalefusion_yolox::trainable_params: batch-norm running statistics are buffers."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def inverse_sigmoid(x):
    """crates/dino/src/position.rs `inverse_sigmoid`."""
    x = x.clamp(INVERSE_SIGMOID_EPS, 1.0 - INVERSE_SIGMOID_EPS)
    return torch.log(x / (1.0 - x))


def inverse_sigmoid_np(x):
    x = np.clip(x, INVERSE_SIGMOID_EPS, 1.0 - INVERSE_SIGMOID_EPS)
    return np.log(x / (1.0 - x))


@dataclass
class HeadOutput:
    """crates/dino/src/output.rs `HeadOutput`."""

    logits: torch.Tensor  # [B, Q, K]
    boxes: torch.Tensor  # [B, Q, 4] cx, cy, w, h in 0..1
    boxes3d: Optional[torch.Tensor]  # [B, Q, 11] encoded, None for the encoder proposals


@dataclass
class DnMeta:
    """output.rs `DnMeta`: `groups` groups of 2·max_gt queries (positives, then negatives)."""

    groups: int
    max_gt: int
    num_gt: List[int]

    def group_size(self):
        return 2 * self.max_gt

    def num_queries(self):
        return self.groups * self.group_size()


@dataclass
class ImageTargets:
    """output.rs `ImageTargets` (host side): labels, (cx, cy, w, h), raw 3D box + velocity."""

    labels: List[int]
    boxes: np.ndarray  # [T, 4]
    boxes3d: np.ndarray  # [T, 11] x, y, z, l, w, h, sin ry, cos ry, vx, vy, vz
    ignore: List[bool]


# --- lidar / radar: crates/pillars ------------------------------------------------------------


class PfnLayer(nn.Module):
    """crates/pillars/src/pfn.rs `PfnLayer`: linear (no bias) -> batch norm -> ReLU."""

    def __init__(self, cin, cout):
        super().__init__()
        self.linear = nn.Linear(cin, cout, bias=False)
        self.norm = nn.BatchNorm1d(cout, eps=PFN_BN_EPS, momentum=PFN_BN_MOMENTUM)

    def forward_rows(self, rows):
        return F.relu(self.norm(self.linear(rows)))


def masked_max(x, mask):
    """pfn.rs `masked_max`: [B, P, N, C] over the real points -> [B, P, C], empty pillars 0."""
    padded = (mask <= 0.5).unsqueeze(3)
    pooled = x.masked_fill(padded, PAD_VALUE).amax(2)
    empty = (mask.amax(2) <= 0.5).unsqueeze(2)
    return pooled.masked_fill(empty, 0.0)


class PillarEncoder(nn.Module):
    """crates/pillars/src/encoder.rs `PillarEncoder` with `real_point_norm = true` (the preset's,
    `[pillars] real_point_norm` defaults to true): the real points alone through the PFN
    layers, scattered back into the dense [B, P, N, C] layout for the pillar max, written into
    the [B, C, grid_h, grid_w] map."""

    def __init__(self, in_features, widths, grid, input_scale):
        super().__init__()
        self.grid = grid
        ins = [in_features] + [2 * w for w in widths[:-1]]  # later layers see [x, max(x)]
        self.layers = nn.ModuleList(PfnLayer(i, w) for i, w in zip(ins, widths))
        # A constant of the config, not a weight (Burn: `#[module(skip)]`).
        self.register_buffer("input_scale", torch.tensor(input_scale, dtype=torch.float32))
        self.out_channels = widths[-1]

    def forward(self, points, mask):
        b, p, n, d = points.shape
        gh, gw = self.grid
        assert p == gh * gw, f"pillar encoder: {p} pillars for a {gh} x {gw} grid"
        points = points * self.input_scale.view(1, 1, 1, d)
        rows = b * p * n
        real = torch.nonzero(mask.reshape(rows) > 0.5).flatten()
        if real.numel() == 0:  # no point at all: a batch norm of nothing would be NaN
            pooled = points.new_zeros(b, p, self.out_channels)
        else:

            def dense(y):
                out = y.new_zeros(rows, y.shape[1]).index_add(0, real, y)
                return out.view(b, p, n, y.shape[1])

            x = points.reshape(rows, d).index_select(0, real)
            for layer in self.layers[:-1]:
                y = layer.forward_rows(x)
                c = y.shape[1]
                pooled = masked_max(dense(y), mask).unsqueeze(2).expand(b, p, n, c)
                x = torch.cat([y, pooled.reshape(rows, c).index_select(0, real)], 1)
            pooled = masked_max(dense(self.layers[-1].forward_rows(x)), mask)
        return pooled.reshape(b, gh, gw, -1).permute(0, 3, 1, 2)


# --- neck: crates/fusion ----------------------------------------------------------------------


class DynamicFusion(nn.Module):
    """crates/fusion/src/dynamic.rs (BEVFusion's dynamic fusion):
    F = ReLU(BN(conv3x3([L, R, C]))), y = σ(W·avgpool(F) + b) ⊙ F."""

    def __init__(self, cl, cr, cc, cout):
        super().__init__()
        self.reduce = nn.Conv2d(cl + cr + cc, cout, 3, padding=1, bias=False)
        self.norm = nn.BatchNorm2d(cout, eps=BURN_BN_EPS, momentum=BURN_BN_MOMENTUM)
        self.attention = nn.Conv2d(cout, cout, 1)

    def forward(self, lidar, radar, camera):
        fused = F.relu(self.norm(self.reduce(torch.cat([lidar, radar, camera], 1))))
        weights = torch.sigmoid(self.attention(fused.mean((2, 3), keepdim=True)))
        return fused * weights


class FusionFpn(nn.Module):
    """crates/fusion/src/fpn.rs: 1x1 laterals, top-down nearest 2x sums, 3x3 outputs."""

    def __init__(self, cins, cout):
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, cout, 1) for c in cins)
        self.output = nn.ModuleList(nn.Conv2d(cout, cout, 3, padding=1) for _ in cins)

    def forward(self, x8, x16, x32):
        up = lambda t: F.interpolate(t, scale_factor=2, mode="nearest")  # noqa: E731
        t32 = self.lateral[2](x32)
        t16 = self.lateral[1](x16) + up(t32)
        t8 = self.lateral[0](x8) + up(t16)
        return [self.output[0](t8), self.output[1](t16), self.output[2](t32)]


class FusionNeck(nn.Module):
    """crates/fusion/src/neck.rs: fused = DynamicFusion(L, R, C8), then FPN(fused, C16, C32)."""

    def __init__(self, cl, cr, camera, fused, out):
        super().__init__()
        self.fusion = DynamicFusion(cl, cr, camera[0], fused)
        self.fpn = FusionFpn([fused, camera[1], camera[2]], out)

    def forward(self, lidar, radar, camera):
        return self.fpn(self.fusion(lidar, radar, camera[0]), camera[1], camera[2])


def zero_samples(x, dropped):
    """crates/fusion/src/inputs.rs `zero_samples`: written zeros (not a product)."""
    if not any(dropped):
        return x
    mask = torch.tensor(dropped, dtype=torch.bool).view(-1, *([1] * (x.dim() - 1)))
    return x.masked_fill(mask, 0.0)


def sample_dropout(batch_size, prob, rng):
    """crates/fusion/src/dropout.rs `ModalityDropout::sample`: w.p. `prob` one of lidar, radar,
    camera per sample. (A numpy stream, not ChaCha8: same distribution, other draws.)"""
    return [
        ["lidar", "radar", "camera"][int(rng.integers(3))] if rng.random() < prob else None
        for _ in range(batch_size)
    ]


# --- head: crates/dino ------------------------------------------------------------------------


def sine_embedding_2d(h, w, d, temperature):
    """position.rs `sine_embedding_2d`: [H·W, d], y then x, (sin, cos) interleaved."""
    half = d // 2
    freqs = temperature ** (2.0 * torch.arange(half // 2, dtype=torch.float32) / half)

    def axis(size):
        u = (torch.arange(size, dtype=torch.float32) + 0.5) / size * (2 * math.pi)
        phase = u[:, None] / freqs
        return torch.stack([phase.sin(), phase.cos()], -1).reshape(size, half)

    ey, ex = axis(h), axis(w)
    return torch.cat([ey[:, None].expand(h, w, half), ex[None].expand(h, w, half)], -1).reshape(
        h * w, d
    )


def sine_embedding_boxes(boxes, d):
    """position.rs `sine_embedding_boxes`: [B, N, 4] -> [B, N, 2d], order (y, x, w, h)."""
    b, n, _ = boxes.shape
    half = d // 2
    inv = 1.0 / BOX_TEMPERATURE ** (2.0 * torch.arange(half // 2, dtype=torch.float32) / half)
    phase = (boxes * (2 * math.pi)).unsqueeze(3) * inv
    per_coord = torch.stack([phase.sin(), phase.cos()], 4).reshape(b, n, 4, half)
    return per_coord[:, :, [1, 0, 2, 3]].reshape(b, n, 2 * d)


def token_centres(shapes):
    """encoder.rs `token_centres`: [S, 2] normalized pixel centres of every level's tokens."""
    out = []
    for h, w in shapes:
        ys, xs = torch.meshgrid(
            (torch.arange(h, dtype=torch.float32) + 0.5) / h,
            (torch.arange(w, dtype=torch.float32) + 0.5) / w,
            indexing="ij",
        )
        out.append(torch.stack([xs, ys], -1).reshape(h * w, 2))
    return torch.cat(out, 0)


def proposals(shapes):
    """query_selection.rs `proposals`: [S, 4] anchors (inverse-sigmoid) and their validity."""
    values, valid = [], []
    for level, (h, w) in enumerate(shapes):
        size = PROPOSAL_SIZE * 2.0**level
        ys, xs = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
        a = np.stack([xs, ys, np.full_like(xs, size), np.full_like(xs, size)], -1).reshape(-1, 4)
        ok = np.all((a > PROPOSAL_VALID) & (a < 1.0 - PROPOSAL_VALID), 1)
        values.append(np.where(ok[:, None], inverse_sigmoid_np(a), 0.0))
        valid.append(ok)
    return (
        torch.from_numpy(np.concatenate(values).astype(np.float32)),
        torch.from_numpy(np.concatenate(valid)),
    )


class Mlp(nn.Module):
    """crates/dino/src/mlp.rs: linear layers with ReLU between; `zero_last` as DINO's box heads."""

    def __init__(self, din, hidden, dout, layers, zero_last=False):
        super().__init__()
        dims = [din] + [hidden] * (layers - 1) + [dout]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        if zero_last:
            nn.init.zeros_(self.layers[-1].weight)
            nn.init.zeros_(self.layers[-1].bias)

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i + 1 < len(self.layers):
                x = F.relu(x)
        return x


def class_head(d, k):
    """query_selection.rs `class_head`: bias at the focal prior −ln((1 − π)/π)."""
    linear = nn.Linear(d, k)
    nn.init.constant_(linear.bias, -math.log((1.0 - PRIOR_PROB) / PRIOR_PROB))
    return linear


def xavier_linear(d_in, d_out):
    linear = nn.Linear(d_in, d_out)
    nn.init.xavier_uniform_(linear.weight)
    nn.init.zeros_(linear.bias)
    return linear


class MsDeformAttn(nn.Module):
    """crates/dino/src/encoder.rs `MsDeformAttn`, Deformable DETR's initialization (zero
    offset / attention weights, radial offset bias, Xavier value / output projections)."""

    def __init__(self, d, m, levels, points):
        super().__init__()
        self.m, self.levels, self.points = m, levels, points
        self.sampling_offsets = nn.Linear(d, m * levels * points * 2)
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(m, dtype=torch.float32) * (2 * math.pi / m)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = grid / grid.abs().amax(-1, keepdim=True)
        scale = torch.arange(1, points + 1, dtype=torch.float32).view(1, 1, points, 1)
        bias = grid.view(m, 1, 1, 2).expand(m, levels, points, 2) * scale
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.reshape(-1))
        self.attention_weights = nn.Linear(d, m * levels * points)
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        self.value_proj = xavier_linear(d, d)
        self.output_proj = xavier_linear(d, d)

    def forward(self, query, reference, boxes_reference, value_in, shapes):
        """`reference` [B, Q, 2] points (offsets in level pixels, the encoder) or, with
        `boxes_reference`, [B, Q, 4] boxes (offsets relative to the box, the decoder)."""
        b, q, d = query.shape
        s = value_in.shape[1]
        m, lv, p = self.m, self.levels, self.points
        value = self.value_proj(value_in).view(b, s, m, d // m)
        offsets = self.sampling_offsets(query).view(b, q, m, lv, p, 2)
        weights = self.attention_weights(query).view(b, q, m, lv * p).softmax(3)
        weights = weights.view(b, q, m, lv, p)
        if boxes_reference:
            centre = reference[..., :2].reshape(b, q, 1, 1, 1, 2)
            half_wh = (reference[..., 2:] * (0.5 / p)).reshape(b, q, 1, 1, 1, 2)
            loc = centre + offsets * half_wh
        else:
            norm = torch.tensor([[w, h] for h, w in shapes], dtype=torch.float32)
            loc = reference.reshape(b, q, 1, 1, 1, 2) + offsets / norm.view(1, 1, 1, lv, 1, 2)
        return self.output_proj(ms_deform_attn(value, shapes, loc, weights))


class Ffn(nn.Module):
    """encoder.rs `Ffn`: Linear(d, d_ffn), ReLU, Linear(d_ffn, d)."""

    def __init__(self, d, hidden):
        super().__init__()
        self.linear1 = nn.Linear(d, hidden)
        self.linear2 = nn.Linear(hidden, d)

    def forward(self, x):
        return self.linear2(F.relu(self.linear1(x)))


def post_norm_ffn(norm_a, ffn, norm_b, x, attn):
    """encoder.rs `post_norm_ffn`."""
    x = norm_a(x + attn)
    return norm_b(x + ffn(x))


class EncoderLayer(nn.Module):
    """encoder.rs `EncoderLayer`: post-norm MSDA self-attention and FFN."""

    def __init__(self, d, m, levels, points, ffn):
        super().__init__()
        self.self_attn = MsDeformAttn(d, m, levels, points)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = Ffn(d, ffn)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, x, pos, reference, shapes):
        attn = self.self_attn(x + pos, reference, False, x, shapes)
        return post_norm_ffn(self.norm1, self.ffn, self.norm2, x, attn)


class QuerySelection(nn.Module):
    """crates/dino/src/query_selection.rs: encoder proposals, top-K by the largest class logit,
    their detached boxes as references, learnable content queries."""

    def __init__(self, d, k, num_queries):
        super().__init__()
        self.enc_output = nn.Linear(d, d)
        self.enc_output_norm = nn.LayerNorm(d)
        self.enc_class = class_head(d, k)
        self.enc_box = Mlp(d, d, 4, 3, zero_last=True)
        self.content = nn.Embedding(num_queries, d)
        nn.init.normal_(self.content.weight)
        self.num_queries = num_queries

    def forward(self, memory, shapes):
        b, s, d = memory.shape
        anchors, valid = proposals(shapes)
        k = min(self.num_queries, s)
        invalid = ~valid
        memory = memory.masked_fill(invalid.view(1, s, 1), 0.0)
        memory = self.enc_output_norm(self.enc_output(memory))
        logits = self.enc_class(memory)
        boxes_unsig = self.enc_box(memory) + anchors
        score = logits.detach().amax(2).masked_fill(invalid.view(1, s), -1e9)
        index = score.topk(k, 1).indices
        logits = logits.gather(1, index.unsqueeze(2).expand(b, k, logits.shape[2]))
        boxes_unsig = boxes_unsig.gather(1, index.unsqueeze(2).expand(b, k, 4))
        content = self.content.weight[:k].unsqueeze(0).expand(b, k, d)
        return content, boxes_unsig.detach(), HeadOutput(logits, torch.sigmoid(boxes_unsig), None)


def noise_box(bx, negative, scale, rng):
    """denoising.rs `noise_box`: corners moved by ±r·λ·(w/2, h/2), r in [0,1) or [1,2)."""
    cx, cy, w, h = bx
    corners = np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
    half = np.array([w / 2, h / 2, w / 2, h / 2])
    sign = np.where(rng.random(4) < 0.5, 1.0, -1.0)
    part = rng.random(4) + (1.0 if negative else 0.0)
    x1, y1, x2, y2 = np.clip(corners + sign * part * half * scale, 0.0, 1.0)
    return [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]


def noised_targets(targets, dn_number, num_classes, label_noise, box_noise, seed):
    """denoising.rs `noised_targets` (numpy stream instead of ChaCha8: the same layout)."""
    objects = [
        [(t.labels[i], t.boxes[i]) for i in range(len(t.labels)) if not t.ignore[i]]
        for t in targets
    ]
    max_gt = max((len(o) for o in objects), default=0)
    if dn_number == 0 or max_gt == 0:
        return None
    meta = DnMeta(max(dn_number // (2 * max_gt), 1), max_gt, [len(o) for o in objects])
    n = meta.num_queries()
    labels = [None] * (len(targets) * n)
    boxes = np.full((len(targets) * n, 4), 0.5)
    rng = np.random.default_rng(seed)
    label_p = label_noise * 0.5
    for g in range(meta.groups):
        for b, objs in enumerate(objects):
            for i, (label, bx) in enumerate(objs):
                for negative in (False, True):
                    slot = b * n + g * meta.group_size() + int(negative) * max_gt + i
                    noisy = label
                    if label_p > 0 and rng.random() < label_p:
                        noisy = int(rng.integers(num_classes))
                    labels[slot] = noisy
                    boxes[slot] = noise_box(bx, negative, box_noise, rng)
    return meta, labels, boxes


def attention_mask(meta, num_matching):
    """denoising.rs `attention_mask` (True = may not attend), its denoising rows only:
    [N_dn, N_dn + Q]."""
    n, gs = meta.num_queries(), meta.group_size()
    t = n + num_matching
    row = torch.arange(n).view(n, 1)
    col = torch.arange(t).view(1, t)
    return (col < n) & (row // gs != col // gs)


class Denoising(nn.Module):
    """crates/dino/src/denoising.rs: label embeddings of the noised ground truth, references
    σ⁻¹(noised box); padding slots zero content, reference 0."""

    def __init__(self, d, k):
        super().__init__()
        self.label_embed = nn.Embedding(k, d)
        nn.init.normal_(self.label_embed.weight)
        self.k = k

    def forward(self, targets, seed):
        noised = noised_targets(
            targets, DN_NUMBER, self.k, LABEL_NOISE_RATIO, BOX_NOISE_SCALE, seed
        )
        if noised is None:
            return None
        meta, labels, boxes = noised
        b, n = len(targets), meta.num_queries()
        keep = torch.tensor([0.0 if lbl is None else 1.0 for lbl in labels]).view(b, n, 1)
        ids = torch.tensor([0 if lbl is None else lbl for lbl in labels]).view(b, n)
        content = self.label_embed(ids) * keep
        ref = np.where(keep.view(-1, 1).numpy() > 0, inverse_sigmoid_np(boxes), 0.0)
        return content, torch.from_numpy(ref.astype(np.float32)).view(b, n, 4), meta


class MultiHeadAttention(nn.Module):
    """burn-nn's `MultiHeadAttention` as the decoder builds it (crates/dino/src/decoder.rs):
    q, k, v, output projections, no key bias (the softmax cancels it), no dropout. The
    attention itself is PyTorch's `scaled_dot_product_attention`: the same softmax(qk/√d_k)v;
    Burn sets a hidden score to -1e4, PyTorch to -inf, and either gives the key weight 0
    (every row sees at least its own group)."""

    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(d, d)
        self.key = nn.Linear(d, d, bias=False)
        self.value = nn.Linear(d, d)
        self.output = nn.Linear(d, d)

    def forward(self, q, k, v, hidden=None):
        b, lq, d = q.shape
        lk, h = k.shape[1], self.heads

        def split(x, n):
            return x.view(b, n, h, d // h).transpose(1, 2)

        mask = None if hidden is None else ~hidden.unsqueeze(1)  # True: may attend
        ctx = F.scaled_dot_product_attention(
            split(self.query(q), lq), split(self.key(k), lk), split(self.value(v), lk), mask
        )
        return self.output(ctx.transpose(1, 2).reshape(b, lq, d))


class DecoderLayer(nn.Module):
    """decoder.rs `DecoderLayer`: self-attention (matching queries among themselves, denoising
    queries over [denoising, matching] under the mask), MSDA cross-attention, FFN; post-norm."""

    def __init__(self, d, m, levels, points, ffn):
        super().__init__()
        self.self_attn = MultiHeadAttention(d, m)
        self.norm2 = nn.LayerNorm(d)
        self.cross_attn = MsDeformAttn(d, m, levels, points)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = Ffn(d, ffn)
        self.norm3 = nn.LayerNorm(d)

    def self_attention(self, m_tgt, m_pos, dn):
        m_q = m_tgt + m_pos
        dn_out = None
        if dn is not None:
            tgt, pos, mask = dn
            q = tgt + pos
            ctx = self.self_attn(
                q, torch.cat([q, m_q], 1), torch.cat([tgt, m_tgt], 1), mask
            )
            dn_out = self.norm2(tgt + ctx)
        ctx = self.self_attn(m_q, m_q, m_tgt)
        return self.norm2(m_tgt + ctx), dn_out

    def cross_and_ffn(self, tgt, pos, reference, memory, shapes):
        attn = self.cross_attn(tgt + pos, reference, True, memory, shapes)
        return post_norm_ffn(self.norm1, self.ffn, self.norm3, tgt, attn)


class DepthMap:
    """crates/dino/src/depth.rs `DepthMap`: per stride-8 cell ln of the nearest LiDAR point's
    depth, the prior where there is none; read under a box's centre (detached)."""

    def __init__(self, nearest, grid, ln_prior):
        self.grid = grid
        empty = nearest <= 0.0
        self.ln_depth = nearest.clamp_min(MIN_DEPTH).log().masked_fill(empty, ln_prior)

    def at(self, boxes):
        gh, gw = self.grid
        b, n, _ = boxes.shape

        def cell(i, size):
            return (boxes[..., i] * size).floor().long().clamp(0, size - 1)

        index = cell(1, gh) * gw + cell(0, gw)
        return self.ln_depth.gather(1, index).view(b, n, 1).detach()


class Part:
    """decoder.rs `Part`: the running state of the matching or the denoising queries."""

    def __init__(self, tgt, reference, ln_depth):
        self.tgt = tgt
        self.reference = reference  # b_{l-1}, detached
        self.reference_undetached = reference  # b'_{l-1}
        self.ln_depth = ln_depth

    def advance(self, boxes, ln_depth):
        self.reference = boxes.detach()
        self.reference_undetached = boxes
        self.ln_depth = ln_depth


class Decoder(nn.Module):
    """crates/dino/src/decoder.rs: deformable decoder with iterative refinement and look
    forward twice; class, 2D box and 3D box heads shared by all layers; `Center3d::Reference`
    3D centres (back-projected from the layer's 2D box) with the depth map read under each
    layer's own box (`depth_per_layer`)."""

    def __init__(self, d, m, levels, points, ffn, layers, k):
        super().__init__()
        self.d = d
        self.layers = nn.ModuleList(
            DecoderLayer(d, m, levels, points, ffn) for _ in range(layers)
        )
        self.ref_point_head = Mlp(2 * d, d, d, 2)
        self.norm = nn.LayerNorm(d)
        self.class_head = class_head(d, k)
        self.box_head = Mlp(d, d, 4, 3, zero_last=True)
        self.box3d_head = Mlp(d, d, BOX3_ENCODED, 3)
        self.ln_depth_prior = math.log(max(DEPTH_PRIOR_M, MIN_DEPTH))

    def query_pos(self, reference):
        return self.ref_point_head(sine_embedding_boxes(reference, self.d))

    def start(self, content, reference_unsig, depth):
        reference = torch.sigmoid(reference_unsig).detach()
        b, n, _ = reference.shape
        if depth is not None:
            ln_depth = depth.at(reference)
        else:
            ln_depth = torch.full((b, n, 1), self.ln_depth_prior)
        return Part(content, reference, ln_depth)

    def predict(self, part, camera, depth):
        hs = self.norm(part.tgt)
        delta = self.box_head(hs)
        boxes = torch.sigmoid(delta + inverse_sigmoid(part.reference_undetached))
        nxt = torch.sigmoid(delta + inverse_sigmoid(part.reference))
        raw3 = self.box3d_head(hs)
        anchor = boxes.detach()
        centre = anchor[..., 0:2] + anchor[..., 2:4] * raw3[..., 0:2]
        direction = (centre - camera[..., 2:4]) / camera[..., 0:2]
        base = depth.at(anchor) if (depth is not None and DEPTH_PER_LAYER) else part.ln_depth
        ln_depth = base + raw3[..., 2:3]
        encoded = torch.cat([direction, ln_depth, raw3[..., 3:]], 2)
        out = HeadOutput(self.class_head(hs), boxes, encoded)
        return out, nxt, ln_depth.detach()

    def forward(self, matching, dn, memory, shapes, intrinsics, depth):
        camera = intrinsics.unsqueeze(1)
        m = self.start(*matching, depth)
        d, mask = (self.start(dn[0], dn[1], depth), dn[2]) if dn is not None else (None, None)
        layers, dn_layers = [], ([] if d is not None else None)
        for layer in self.layers:
            m_pos = self.query_pos(m.reference)
            d_pos = self.query_pos(d.reference) if d is not None else None
            dn_in = (d.tgt, d_pos, mask) if d is not None else None
            m_tgt, d_tgt = layer.self_attention(m.tgt, m_pos, dn_in)
            m.tgt = layer.cross_and_ffn(m_tgt, m_pos, m.reference, memory, shapes)
            out, nxt, ln_depth = self.predict(m, camera, depth)
            layers.append(out)
            m.advance(nxt, ln_depth)
            if d is not None:
                d.tgt = layer.cross_and_ffn(d_tgt, d_pos, d.reference, memory, shapes)
                out, nxt, ln_depth = self.predict(d, camera, depth)
                dn_layers.append(out)
                d.advance(nxt, ln_depth)
        return layers, dn_layers


class Projection(nn.Module):
    """head.rs `Projection`: GN(conv(x)), Xavier-uniform conv weights."""

    def __init__(self, cin, d, k, stride, groups):
        super().__init__()
        self.conv = nn.Conv2d(cin, d, k, stride, (k - 1) // 2)
        nn.init.xavier_uniform_(self.conv.weight)
        self.norm = nn.GroupNorm(groups, d)

    def forward(self, x):
        return self.norm(self.conv(x))


@dataclass
class DinoOutput:
    """output.rs `DinoOutput`."""

    layers: List[HeadOutput]
    encoder: HeadOutput
    dn_layers: Optional[List[HeadOutput]]
    dn_meta: Optional[DnMeta]


class DinoHead(nn.Module):
    """crates/dino/src/head.rs `DinoHead`: input projections (+ one stride-2 extra level),
    sine + level embeddings, encoder, query selection, denoising, decoder."""

    def __init__(self, cin):
        super().__init__()
        d = D_MODEL
        self.input_proj = nn.ModuleList()
        for lvl in range(NUM_LEVELS):
            if lvl < NUM_INPUT_LEVELS:
                self.input_proj.append(Projection(cin, d, 1, 1, NORM_GROUPS))
            else:
                c = cin if lvl == NUM_INPUT_LEVELS else d
                self.input_proj.append(Projection(c, d, 3, 2, NORM_GROUPS))
        self.level_embed = nn.Parameter(torch.randn(NUM_LEVELS, d))
        self.encoder = nn.ModuleList(
            EncoderLayer(d, NUM_HEADS, NUM_LEVELS, NUM_POINTS, FFN_DIM) for _ in range(ENC_LAYERS)
        )
        self.selection = QuerySelection(d, NUM_CLASSES, NUM_QUERIES)
        self.denoising = Denoising(d, NUM_CLASSES)
        self.decoder = Decoder(
            d, NUM_HEADS, NUM_LEVELS, NUM_POINTS, FFN_DIM, DEC_LAYERS, NUM_CLASSES
        )

    def ln_depth_prior(self):
        return self.decoder.ln_depth_prior

    def forward(self, levels, intrinsics, depth=None, targets=None, seed=0):
        maps = []
        for lvl, proj in enumerate(self.input_proj):
            if lvl < NUM_INPUT_LEVELS:
                x = levels[lvl]
            elif lvl == NUM_INPUT_LEVELS:
                x = levels[-1]
            else:
                x = maps[lvl - 1]
            maps.append(proj(x))
        shapes = [tuple(m.shape[2:]) for m in maps]
        b = maps[0].shape[0]
        src, pos = [], []
        for lvl, mp in enumerate(maps):
            _, c, h, w = mp.shape
            src.append(mp.flatten(2).transpose(1, 2))
            p = sine_embedding_2d(h, w, D_MODEL, PIXEL_TEMPERATURE) + self.level_embed[lvl]
            pos.append(p.unsqueeze(0).expand(b, h * w, D_MODEL))
        x, pos = torch.cat(src, 1), torch.cat(pos, 1)
        reference = token_centres(shapes).unsqueeze(0).expand(b, -1, 2)
        for layer in self.encoder:
            x = layer(x, pos, reference, shapes)
        memory = x

        content, reference_unsig, encoder_out = self.selection(memory, shapes)
        num_matching = content.shape[1]
        dn, meta = None, None
        if targets is not None:
            q = self.denoising(targets, seed)
            if q is not None:
                dn_content, dn_ref, meta = q
                mask = attention_mask(meta, num_matching).unsqueeze(0).expand(b, -1, -1)
                dn = (dn_content, dn_ref, mask)
        layers, dn_layers = self.decoder(
            (content, reference_unsig), dn, memory, shapes, intrinsics, depth
        )
        return DinoOutput(layers, encoder_out, dn_layers, meta)


# --- losses: crates/dino/src/{loss,boxes,matcher,criterion}, crates/detector/src/dense.rs ------


def cxcywh_to_xyxy(b):
    c, s = b[..., :2], b[..., 2:] * 0.5
    return torch.cat([c - s, c + s], -1)


def giou_aligned(a, b):
    """boxes.rs `generalized_box_iou_aligned` of (x1, y1, x2, y2) pairs [N, 4] -> [N]."""
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    iw = (torch.minimum(a[:, 2], b[:, 2]) - torch.maximum(a[:, 0], b[:, 0])).clamp_min(0.0)
    ih = (torch.minimum(a[:, 3], b[:, 3]) - torch.maximum(a[:, 1], b[:, 1])).clamp_min(0.0)
    inter = iw * ih
    union = area_a + area_b - inter
    ew = (torch.maximum(a[:, 2], b[:, 2]) - torch.minimum(a[:, 0], b[:, 0])).clamp_min(0.0)
    eh = (torch.maximum(a[:, 3], b[:, 3]) - torch.minimum(a[:, 1], b[:, 1])).clamp_min(0.0)
    enclosing = ew * eh
    return inter / union - (enclosing - union) / enclosing


def sigmoid_focal_loss(logits, targets, num_boxes):
    """loss.rs `sigmoid_focal_loss`: Σ α_t (1 − p_t)^γ BCE / num_boxes."""
    p = torch.sigmoid(logits)
    ce = F.softplus(logits) - logits * targets
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = targets * FOCAL_ALPHA + (1 - targets) * (1 - FOCAL_ALPHA)
    return (alpha_t * (1 - p_t) ** FOCAL_GAMMA * ce).sum() / max(num_boxes, 1.0)


def encode_box3d(raw):
    """box3d.rs `encode` of raw boxes [T, 11] (numpy)."""
    z = np.maximum(raw[:, 2:3], MIN_DEPTH)
    return np.concatenate(
        [raw[:, 0:2] / z, np.log(z), np.log(np.maximum(raw[:, 3:6], MIN_SIZE)), raw[:, 6:8],
         raw[:, 8:11] / VELOCITY_SCALE], 1,
    ).astype(np.float32)


def match_image(logits, boxes, labels, tboxes):
    """matcher.rs `HungarianMatcher::match_image` with cost_3d = 0: focal class cost, L1 and
    −GIoU; SciPy's linear_sum_assignment (the Rust side uses lsap, its port)."""
    prob = 1.0 / (1.0 + np.exp(-logits[:, labels]))  # [Q, T]
    neg = (1 - FOCAL_ALPHA) * prob**FOCAL_GAMMA * -np.log(1 - prob + 1e-8)
    pos = FOCAL_ALPHA * (1 - prob) ** FOCAL_GAMMA * -np.log(prob + 1e-8)
    l1 = np.abs(boxes[:, None, :] - tboxes[None, :, :]).sum(-1)

    def xyxy(b):
        return np.concatenate([b[:, :2] - 0.5 * b[:, 2:], b[:, :2] + 0.5 * b[:, 2:]], 1)

    a, t = xyxy(boxes)[:, None], xyxy(tboxes)[None]
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    iw = np.clip(np.minimum(a[..., 2], t[..., 2]) - np.maximum(a[..., 0], t[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], t[..., 3]) - np.maximum(a[..., 1], t[..., 1]), 0, None)
    inter = iw * ih
    union = area(a) + area(t) - inter
    ew = np.clip(np.maximum(a[..., 2], t[..., 2]) - np.minimum(a[..., 0], t[..., 0]), 0, None)
    eh = np.clip(np.maximum(a[..., 3], t[..., 3]) - np.minimum(a[..., 1], t[..., 1]), 0, None)
    giou = inter / union - (ew * eh - union) / (ew * eh)
    cost = COST_CLASS * (pos - neg) + COST_BBOX * l1 - COST_GIOU * giou
    return linear_sum_assignment(cost.astype(np.float64))


class Criterion:
    """crates/dino/src/criterion/mod.rs `Criterion`: Hungarian matching on the host, focal class,
    L1 + GIoU and 3D L1 terms on the final layer, the auxiliary layers, the encoder proposals
    (2D) and the denoising queries; a query matched to an ignored object takes no loss."""

    def __init__(self, targets):
        self.images = []
        for t in targets:
            self.images.append(
                {
                    "labels": np.asarray(t.labels, dtype=np.int64),
                    "boxes": np.asarray(t.boxes, dtype=np.float32).reshape(-1, 4),
                    "enc3d": encode_box3d(np.asarray(t.boxes3d, np.float32).reshape(-1, 11)),
                    "ignore": list(t.ignore),
                    "kept": [i for i in range(len(t.labels)) if not t.ignore[i]],
                }
            )
        self.num_boxes = max(float(sum(len(im["kept"]) for im in self.images)), 1.0)

    def set_terms(self, head):
        b, q, k = head.logits.shape
        logits = head.logits.detach().numpy()
        boxes = head.boxes.detach().numpy()
        class_rows, matched = [], []
        for bi, im in enumerate(self.images):
            object_of = [None] * q
            if len(im["labels"]):
                qs, os_ = match_image(logits[bi], boxes[bi], im["labels"], im["boxes"])
                for qi, oi in zip(qs, os_):
                    object_of[qi] = int(oi)
            for qi, o in enumerate(object_of):
                row = bi * q + qi
                if o is None:
                    class_rows.append((row, None))
                elif not im["ignore"][o]:
                    class_rows.append((row, int(im["labels"][o])))
                    matched.append((row, bi, o))
        return self.push_terms(head, class_rows, matched, self.num_boxes)

    def dn_terms(self, head, meta):
        n = head.logits.shape[1]
        class_rows, matched = [], []
        for bi, im in enumerate(self.images):
            used = meta.num_gt[bi]
            for g in range(meta.groups):
                start = bi * n + g * meta.group_size()
                for slot, o in enumerate(im["kept"][:used]):
                    class_rows.append((start + slot, int(im["labels"][o])))
                    matched.append((start + slot, bi, o))
                for slot in range(used):
                    class_rows.append((start + meta.max_gt + slot, None))
        return self.push_terms(head, class_rows, matched, self.num_boxes * max(meta.groups, 1))

    def push_terms(self, head, class_rows, matched, normalizer):
        b, q, k = head.logits.shape
        n = b * q
        zero = torch.zeros(())
        terms = []
        if class_rows:
            m = len(class_rows)
            onehot = torch.zeros(m, k)
            for i, (_, label) in enumerate(class_rows):
                if label is not None:
                    onehot[i, label] = 1.0
            flat = head.logits.reshape(n, k)
            if m == n and all(r == i for i, (r, _) in enumerate(class_rows)):
                sel = flat
            else:
                sel = flat.index_select(0, torch.tensor([r for r, _ in class_rows]))
            terms.append(WEIGHT_CLASS * sigmoid_focal_loss(sel, onehot, normalizer))
        if matched:
            idx = torch.tensor([r for r, _, _ in matched])
            pred = head.boxes.reshape(n, 4).index_select(0, idx)
            target = torch.from_numpy(
                np.stack([self.images[bi]["boxes"][o] for _, bi, o in matched])
            )
            terms.append(WEIGHT_BBOX * (pred - target).abs().sum() / max(normalizer, 1.0))
            g = giou_aligned(cxcywh_to_xyxy(pred), cxcywh_to_xyxy(target))
            terms.append(WEIGHT_GIOU * (1 - g).sum() / max(normalizer, 1.0))
            if head.boxes3d is not None:
                p3 = head.boxes3d.reshape(n, BOX3_ENCODED).index_select(0, idx)
                t3 = torch.from_numpy(
                    np.stack([self.images[bi]["enc3d"][o] for _, bi, o in matched])
                )
                terms.append(WEIGHT_3D * (p3 - t3).abs().sum() / max(normalizer, 1.0))
        return sum(terms, zero)

    def __call__(self, out):
        *aux, last = out.layers
        total = self.set_terms(last)
        for layer in aux:  # aux_loss = true
            total = total + self.set_terms(layer)
        total = total + self.set_terms(out.encoder)  # encoder_loss = true
        if out.dn_layers:  # dn_loss = true
            for layer in out.dn_layers:
                total = total + self.dn_terms(layer, out.dn_meta)
        return total


class DenseAuxHead(nn.Module):
    """crates/detector/src/dense.rs `DenseAuxHead`: 3x3 conv -> ReLU -> (1x1 heatmap, 1x1
    regression), CenterNet losses."""

    def __init__(self, channels, classes, weight):
        super().__init__()
        self.conv = nn.Conv2d(channels, DENSE_HIDDEN, 3, padding=1)
        self.heat = nn.Conv2d(DENSE_HIDDEN, classes, 1)
        nn.init.constant_(self.heat.bias, HEAT_BIAS)
        self.reg = nn.Conv2d(DENSE_HIDDEN, DENSE_REG, 1)
        self.weight = weight

    def losses(self, x, targets, image_size):
        h = F.relu(self.conv(x))
        heat, reg = self.heat(h), self.reg(h)
        b, k, gh, gw = heat.shape
        t = dense_targets(targets, k, (gh, gw), image_size, DEPTH_PRIOR_M)
        return self.weight * dense_losses(heat, reg, t)


def dense_targets(targets, classes, grid, image_size, depth_prior_m):
    """dense.rs `dense_targets` (host): Gaussian heatmaps, ignore weights, centre regression."""
    gh, gw = grid
    iw, ih = float(image_size[0]), float(image_size[1])
    sx, sy = gw / iw, gh / ih
    b = len(targets)
    heat = np.zeros((b, classes, gh, gw), np.float32)
    weight = np.ones((b, 1, gh, gw), np.float32)
    centres, reg = [], []
    for bi, t in enumerate(targets):
        taken = set()
        for i in range(len(t.labels)):
            cx, cy, w, h = t.boxes[i]
            cx, cy, w, h = cx * iw * sx, cy * ih * sy, w * iw * sx, h * ih * sy
            if not (math.isfinite(cx) and math.isfinite(cy) and w > 0 and h > 0):
                continue
            x0 = min(max(math.floor(cx), 0), gw - 1)
            y0 = min(max(math.floor(cy), 0), gh - 1)
            if t.ignore[i]:
                # Rust's `as usize` saturates negatives to 0.
                xa, xb = int(max(math.floor(cx - w / 2), 0)), min(max(int(cx + w / 2), 0), gw - 1)
                ya, yb = int(max(math.floor(cy - h / 2), 0)), min(max(int(cy + h / 2), 0), gh - 1)
                weight[bi, 0, ya:yb + 1, xa:xb + 1] = 0.0
                continue
            k = min(t.labels[i], classes - 1)
            sigx, sigy = max(w / 6, 0.5), max(h / 6, 0.5)
            rx, ry = math.ceil(3 * sigx), math.ceil(3 * sigy)
            xs = np.arange(max(x0 - rx, 0), min(x0 + rx, gw - 1) + 1)
            ys = np.arange(max(y0 - ry, 0), min(y0 + ry, gh - 1) + 1)
            g = np.exp(
                -((xs[None] - x0) ** 2) / (2 * sigx * sigx)
                - ((ys[:, None] - y0) ** 2) / (2 * sigy * sigy)
            )
            region = heat[bi, k, ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1]
            np.maximum(region, g, out=region)
            flat = (bi * gh + y0) * gw + x0
            if flat not in taken:
                taken.add(flat)
                z = max(float(t.boxes3d[i][2]), 0.1)
                centres.append(flat)
                reg.append(
                    [cx - x0, cy - y0, math.log(w), math.log(h), math.log(z / depth_prior_m)]
                )
    wflat = weight.reshape(-1)
    for flat in centres:  # a centre always counts, even inside an ignored box
        wflat[flat] = 1.0
    return heat, weight, centres, np.asarray(reg, np.float32).reshape(-1, DENSE_REG)


def dense_losses(heat_logits, reg, t):
    """dense.rs `dense_losses`: penalty-reduced focal loss + centre L1, over the centres."""
    heat, weight, centres, reg_t = t
    b, k, h, w = heat_logits.shape
    n = max(len(centres), 1)
    y = torch.from_numpy(heat)
    pos = (y >= 1.0).float()
    log_p = F.logsigmoid(heat_logits)
    log_q = F.logsigmoid(-heat_logits)
    p, q = log_p.exp(), log_q.exp()
    pos_loss = (q**2 * log_p * pos).sum()
    neg_weight = (1 - y) ** 4 * (1 - pos) * torch.from_numpy(weight)
    neg_loss = (p**2 * log_q * neg_weight).sum()
    focal = -(pos_loss + neg_loss) / n
    if not centres:
        return focal
    pred = reg.permute(0, 2, 3, 1).reshape(b * h * w, DENSE_REG).index_select(
        0, torch.tensor(centres)
    )
    return focal + (pred - torch.from_numpy(reg_t)).abs().sum() / n


# --- post-processing: crates/dino/src/postprocess.rs -------------------------------------------


def decode_box3d(enc):
    """box3d.rs `decode` of encoded boxes [N, 11] (numpy)."""
    z = np.exp(enc[:, 2])
    s, c = enc[:, 6], enc[:, 7]
    norm = np.hypot(s, c)
    ok = (norm > np.finfo(np.float32).tiny) & np.isfinite(norm)
    s = np.where(ok, s / np.where(ok, norm, 1), 0.0)
    c = np.where(ok, c / np.where(ok, norm, 1), 1.0)
    return np.stack(
        [enc[:, 0] * z, enc[:, 1] * z, z, np.exp(enc[:, 3]), np.exp(enc[:, 4]), np.exp(enc[:, 5]),
         s, c, enc[:, 8] * VELOCITY_SCALE, enc[:, 9] * VELOCITY_SCALE,
         enc[:, 10] * VELOCITY_SCALE], 1,
    )


def postprocess(out):
    """postprocess.rs `postprocess`: per image the top-K scores over queries × classes, the
    score threshold, decoded 3D boxes, circle NMS in the BEV per class."""
    logits = out.logits.detach().numpy()
    boxes = out.boxes.detach().numpy()
    boxes3d = out.boxes3d.detach().numpy()
    b, q, k = logits.shape
    result = []
    for bi in range(b):
        scores = 1.0 / (1.0 + np.exp(-logits[bi].reshape(-1)))
        order = np.flatnonzero(~np.isnan(scores))
        # Highest first, ties to the lower index (a stable sort of the negated scores).
        order = order[np.argsort(-scores[order], kind="stable")][:TOP_K]
        order = order[scores[order] >= SCORE_THRESHOLD]
        queries, classes = order // k, order % k
        b3 = decode_box3d(boxes3d[bi, queries]) if len(order) else np.zeros((0, 11))
        kept = []
        for j in range(len(order)):
            r = NMS_RADIUS_M[classes[j]] if classes[j] < len(NMS_RADIUS_M) else 0.0
            if r > 0 and any(
                classes[i] == classes[j]
                and math.hypot(b3[j, 0] - b3[i, 0], b3[j, 2] - b3[i, 2]) < r
                for i in kept
            ):
                continue
            kept.append(j)
        result.append(
            [(int(queries[j]), int(classes[j]), float(scores[order[j]]),
              boxes[bi, queries[j]], b3[j]) for j in kept]
        )
    return result


def to_detections(dets, image_size):
    """postprocess.rs `to_detection`: the 2D box in pixels, the 3D box with rotation_y."""
    w, h = image_size
    out = []
    for query, cls, score, (cx, cy, bw, bh), b3 in dets:
        box2 = ((cx - 0.5 * bw) * w, (cy - 0.5 * bh) * h, (cx + 0.5 * bw) * w, (cy + 0.5 * bh) * h)
        out.append((cls, score, box2, b3[:6], math.atan2(b3[6], b3[7]), b3[8:11]))
    return out


# --- the detector: crates/detector/src/model.rs -------------------------------------------------


class Detector(nn.Module):
    """crates/detector/src/model.rs `Detector`: per-modality backbones, modality dropout,
    dynamic fusion + FPN, DINO head; the dense auxiliary heads for training."""

    def __init__(self, lidar_features, radar_features, grid):
        super().__init__()
        self.grid = grid
        self.lidar = PillarEncoder(
            lidar_features, LIDAR_WIDTHS, grid, point_feature_scales(LIDAR_FEATURES, lidar_features)
        )
        self.radar = PillarEncoder(
            radar_features, RADAR_WIDTHS, grid, point_feature_scales(RADAR_FEATURES, radar_features)
        )
        self.backbone = Yolox(YOLOX_DEPTH, YOLOX_WIDTH, YOLOX_DEPTHWISE)
        base = int(64 * YOLOX_WIDTH)
        camera = (4 * base, 8 * base, 16 * base)  # YOLOX s8, s16, s32 channels
        self.neck = FusionNeck(LIDAR_WIDTHS[-1], RADAR_WIDTHS[-1], camera, FUSED_CHANNELS, D_MODEL)
        self.head = DinoHead(D_MODEL)
        self.dense_fused = DenseAuxHead(D_MODEL, NUM_CLASSES, DENSE_FUSED_WEIGHT)
        self.dense_camera = DenseAuxHead(camera[0], NUM_CLASSES, DENSE_CAMERA_WEIGHT)

    def parts(self):
        return {
            "lidar": self.lidar, "radar": self.radar, "backbone": self.backbone,
            "neck": self.neck, "head": self.head,
            "dense": nn.ModuleList([self.dense_fused, self.dense_camera]),
        }

    def features(self, batch, dropout=None, drop=()):
        """`Detector::features`: the backbones' outputs after any dropout, and the camera's
        stride-8 map before it."""
        image = self.backbone(batch["image"])
        camera_s8 = image[0]
        lidar = self.lidar(batch["lidar_points"], batch["lidar_mask"])
        radar = self.radar(batch["radar_points"], batch["radar_mask"])
        b = lidar.shape[0]
        choices = list(dropout) if dropout is not None else [None] * b
        # `ForwardOptions::dropped`: dropped for all samples by `drop`, or for one by its choice.
        pick = lambda m: [m in drop or c == m for c in choices]  # noqa: E731
        lidar = zero_samples(lidar, pick("lidar"))
        radar = zero_samples(radar, pick("radar"))
        image = [zero_samples(x, pick("camera")) for x in image]
        return lidar, radar, image, camera_s8, pick("lidar")

    def lidar_depth_map(self, batch, lidar_dropped):
        """`Detector::lidar_depth_map`: per pillar the nearest real point's depth z."""
        points, mask = batch["lidar_points"], batch["lidar_mask"]
        b, p, n, _ = points.shape
        z = points[..., LIDAR_DEPTH_FEATURE]
        unusable = (mask <= 0.5) | (z <= 0.0)
        nearest = z.masked_fill(unusable, F32_MAX).amin(2)
        dropped = torch.tensor(lidar_dropped, dtype=torch.bool).view(b, 1)
        empty = (nearest >= F32_MAX) | dropped
        return DepthMap(nearest.masked_fill(empty, 0.0), self.grid, self.head.ln_depth_prior())

    def forward_all(self, batch, dropout=None, drop=(), targets=None, seed=0):
        lidar, radar, image, camera_s8, lidar_dropped = self.features(batch, dropout, drop)
        depth = self.lidar_depth_map(batch, lidar_dropped)
        levels = self.neck(lidar, radar, image)
        out = self.head(levels, batch["intrinsics"], depth, targets, seed)
        return out, levels[0], camera_s8

    def loss(self, batch, targets, seed):
        """`Detector::loss`: modality dropout from `seed`, denoising from the targets, the
        criterion plus the dense heads' losses."""
        choices = sample_dropout(len(targets), MODALITY_DROPOUT, np.random.default_rng(seed))
        out, fused_s8, camera_s8 = self.forward_all(
            batch, dropout=choices, targets=targets, seed=seed ^ DN_SEED_XOR
        )
        total = Criterion(targets)(out)
        total = total + self.dense_fused.losses(fused_s8, targets, batch["image_size"])
        total = total + self.dense_camera.losses(camera_s8, targets, batch["image_size"])
        return total

    def detect(self, batch, drop=()):
        """`Detector::detect`: the forward pass, post-processing, detections in pixels."""
        out, _, _ = self.forward_all(batch, drop=drop)
        return [to_detections(d, batch["image_size"]) for d in postprocess(out.layers[-1])]


def image_targets(batch):
    """crates/detector/src/targets.rs `image_targets`: the padded tensors to host targets."""
    classes = batch["classes"].numpy()
    boxes2d = batch["boxes2d"].numpy()
    raw = np.concatenate([batch["boxes3d"].numpy(), batch["velocities"].numpy()], 2)
    ignore = batch["ignore"].numpy()
    out = []
    for i, n in enumerate(batch["num_targets"]):
        n = min(n, classes.shape[1])
        assert (classes[i, :n] >= 0).all(), f"sample {i} has a padding class among its targets"
        out.append(
            ImageTargets(
                [int(c) for c in classes[i, :n]], boxes2d[i, :n].copy(), raw[i, :n].copy(),
                [bool(v) for v in ignore[i, :n]],
            )
        )
    return out


# --- inputs ----------------------------------------------------------------------------------

FLOAT_TENSORS = ["image", "lidar_points", "lidar_mask", "radar_points", "radar_mask",
                 "boxes2d", "boxes3d", "velocities", "intrinsics"]


def load_batch(path):
    """One batch the Rust bench wrote: meta.json (shapes, num_targets, grid, image_size) and
    raw little-endian C-order tensors (`NAME.f32`, `classes.i64`, `valid.u8`, `ignore.u8`)."""
    with open(os.path.join(path, "meta.json")) as f:
        meta = json.load(f)
    shapes = meta.get("shapes", meta)
    batch = {}
    for name, ext, dtype in [(n, "f32", "<f4") for n in FLOAT_TENSORS] + [
        ("classes", "i64", "<i8"), ("valid", "u8", "u1"), ("ignore", "u8", "u1")
    ]:
        data = np.fromfile(os.path.join(path, f"{name}.{ext}"), dtype=dtype)
        batch[name] = torch.from_numpy(data.reshape(shapes[name]).astype(dtype.replace("<", "=")))
    batch["valid"] = batch["valid"].bool()
    batch["ignore"] = batch["ignore"].bool()
    batch["num_targets"] = [int(n) for n in meta["num_targets"]]
    batch["grid"] = tuple(int(v) for v in meta["grid"])
    batch["image_size"] = tuple(int(v) for v in meta["image_size"])
    return batch


def synthetic_batch(b, seed, image=(384, 192), lidar_points=32, radar_points=8,
                    lidar_occupancy=0.75, lidar_max=8, radar_occupancy=0.12, radar_max=4,
                    targets=28, kept=9):
    """Random inputs with the default rig's shapes (`SampleConfig::default()`, dt feature on)
    and about the occupancy of the Rust bench's real batch (its busiest simulated samples):
    a 384 x 192 image (grid 24 x 48, P = 1152 pillars); LiDAR [B, P, 32, 11] with 75 % of the
    pillars holding 1..8 real points (the real batch: 76 %, 4.3 points on average); radar
    [B, P, 8, 13] with 12 % holding 1..4 points (real: 12 %, 2.6); 28 targets per image of
    which the first 9 count and the rest are ignored (real: 8-9 of 27-28); the simulator's
    70° camera with a 2:1 image."""
    g = torch.Generator().manual_seed(seed)
    w, h = image
    gh, gw = h // STRIDE, w // STRIDE
    p = gh * gw
    dl = len(LIDAR_FEATURES) + len(PILLAR_EXTRA_FEATURES)
    dr = len(RADAR_FEATURES) + len(PILLAR_EXTRA_FEATURES)

    def pillars(n, d, occupancy, max_real, z_col=2):
        occupied = torch.rand(b, p, generator=g) < occupancy
        count = torch.randint(1, max_real + 1, (b, p), generator=g) * occupied
        mask = (torch.arange(n).view(1, 1, n) < count.unsqueeze(2)).float()  # real points first
        pts = torch.randn(b, p, n, d, generator=g)
        pts[..., z_col] = 2.0 + 78.0 * torch.rand(b, p, n, generator=g)  # depth z > 0, metres
        return pts * mask.unsqueeze(3), mask

    lp, lm = pillars(lidar_points, dl, lidar_occupancy, lidar_max)
    rp, rm = pillars(radar_points, dr, radar_occupancy, radar_max)
    cxcy = 0.1 + 0.8 * torch.rand(b, targets, 2, generator=g)
    wh = 0.02 + 0.18 * torch.rand(b, targets, 2, generator=g)
    ry = (torch.rand(b, targets, generator=g) - 0.5) * 2 * math.pi
    box3 = torch.cat([
        torch.randn(b, targets, 2, generator=g) * 5,
        5 + 60 * torch.rand(b, targets, 1, generator=g),
        1 + 3 * torch.rand(b, targets, 3, generator=g),
        ry.sin().unsqueeze(2), ry.cos().unsqueeze(2),
    ], 2)
    ignore = torch.zeros(b, targets, dtype=torch.bool)
    ignore[:, kept:] = True
    return {
        "image": torch.randn(b, 3, h, w, generator=g),
        "lidar_points": lp, "lidar_mask": lm, "radar_points": rp, "radar_mask": rm,
        "classes": torch.randint(0, NUM_CLASSES, (b, targets), generator=g),
        "boxes2d": torch.cat([cxcy, wh], 2), "boxes3d": box3,
        "velocities": torch.randn(b, targets, 3, generator=g) * 3,
        "valid": torch.ones(b, targets, dtype=torch.bool), "ignore": ignore,
        "intrinsics": torch.tensor([[0.714_074, 1.428_148, 0.5, 0.5]]).repeat(b, 1),
        "num_targets": [targets] * b, "grid": (gh, gw), "image_size": (w, h),
    }


def get_batch(args, b, seed):
    path = os.path.join(args.inputs, f"batch{b}")
    if not args.synthetic and os.path.exists(os.path.join(path, "meta.json")):
        print(f"inputs: {path}", flush=True)
        return load_batch(path)
    print(f"inputs: synthetic, batch {b}" + ("" if args.synthetic else f" ({path} not found)"),
          flush=True)
    return synthetic_batch(b, seed)


def describe(batch):
    shape = lambda n: list(batch[n].shape)  # noqa: E731
    real = lambda n: int(batch[n].sum())  # noqa: E731
    return (f"image {shape('image')}, lidar {shape('lidar_points')} ({real('lidar_mask')} points), "
            f"radar {shape('radar_points')} ({real('radar_mask')} points), "
            f"targets {batch['num_targets']}")


# --- timing ----------------------------------------------------------------------------------


def median(v):
    return sorted(v)[len(v) // 2]  # the upper median, as the Rust side (v[len / 2])


def build(batch):
    torch.manual_seed(1)
    return Detector(batch["lidar_points"].shape[3], batch["radar_points"].shape[3], batch["grid"])


def infer_by_part(model, one, iters):
    """crates/bench/src/model.rs `infer_by_part`: the parts one after the other (the head
    without the depth map, as there), then the post-processing."""
    names = ["lidar", "radar", "backbone", "neck", "head", "postprocess"]
    runs = []
    with torch.no_grad():
        for i in range(iters + 1):
            laps = []
            t = time.perf_counter()

            def lap():
                nonlocal t
                now = time.perf_counter()
                laps.append(now - t)
                t = now

            lidar = model.lidar(one["lidar_points"], one["lidar_mask"])
            lap()
            radar = model.radar(one["radar_points"], one["radar_mask"])
            lap()
            image = model.backbone(one["image"])
            lap()
            levels = model.neck(lidar, radar, list(image))
            lap()
            out = model.head(levels, one["intrinsics"], None, None, 0)
            lap()
            postprocess(out.layers[-1])
            lap()
            if i > 0:
                runs.append(laps)
    return {n: 1e3 * median([r[k] for r in runs]) for k, n in enumerate(names)}


def infer_whole(model, one, iters):
    times = []
    with torch.no_grad():
        for i in range(iters + 1):
            t = time.perf_counter()
            model.detect(one)
            if i > 0:
                times.append(time.perf_counter() - t)
    return 1e3 * median(times)


def train_steps(batch, iters):
    """model.rs `train_steps`: AdamW steps of a fresh model; step i draws its dropout from i."""
    model = build(batch).train()
    optim = torch.optim.AdamW(model.parameters(), lr=LEARNING_RATE, betas=(0.9, 0.999),
                              eps=1e-5, weight_decay=1e-4)
    targets = image_targets(batch)
    steps, phases = [], []
    for i in range(iters + 1):
        t = time.perf_counter()
        total = model.loss(batch, targets, i)
        total.item()
        forward = time.perf_counter() - t
        total.backward()
        backward = time.perf_counter() - t - forward
        optim.step()
        optim.zero_grad(set_to_none=True)
        whole = time.perf_counter() - t
        if i > 0:
            steps.append(whole)
            phases.append((forward, backward, whole - forward - backward))
    loss = float(total.detach())
    return (1e3 * median(steps),
            {n: 1e3 * median([p[k] for p in phases])
             for k, n in enumerate(["forward", "backward", "optimizer"])},
            loss)


def train_by_part(batch, iters):
    """Forward + backward of each part alone at the training batch: the point encoders, the
    backbone and the neck with the sum of their outputs as the loss (the neck on the others'
    detached outputs); the head with its real losses (denoising, depth map, matching); the
    dense heads with theirs."""
    model = build(batch).train()
    targets = image_targets(batch)
    with torch.no_grad():
        lidar = model.lidar(batch["lidar_points"], batch["lidar_mask"])
        radar = model.radar(batch["radar_points"], batch["radar_mask"])
        image = list(model.backbone(batch["image"]))
        levels = model.neck(lidar, radar, image)
    depth = model.lidar_depth_map(batch, [False] * len(targets))

    def total(outs):
        return sum(o.sum() for o in outs)

    def head_loss():
        out = model.head(levels, batch["intrinsics"], depth, targets, DN_SEED_XOR)
        return Criterion(targets)(out)

    def dense_loss():
        return (model.dense_fused.losses(levels[0], targets, batch["image_size"])
                + model.dense_camera.losses(image[0], targets, batch["image_size"]))

    cases = {
        "lidar": lambda: model.lidar(batch["lidar_points"], batch["lidar_mask"]).sum(),
        "radar": lambda: model.radar(batch["radar_points"], batch["radar_mask"]).sum(),
        "backbone": lambda: total(model.backbone(batch["image"])),
        "neck": lambda: total(model.neck(lidar, radar, image)),
        "head": head_loss,
        "dense": dense_loss,
    }
    result = {}
    for name, loss in cases.items():
        times = []
        for i in range(iters + 1):
            model.zero_grad(set_to_none=True)
            t = time.perf_counter()
            loss().backward()
            if i > 0:
                times.append(time.perf_counter() - t)
        result[name] = 1e3 * median(times)
    return result


def check_shapes(model, batch):
    """One training-mode forward with denoising: the shapes every part hands on."""
    targets = image_targets(batch)
    with torch.no_grad():
        lidar, radar, image, _, _ = model.features(batch)
        levels = model.neck(lidar, radar, image)
        depth = model.lidar_depth_map(batch, [False] * len(targets))
        out = model.head(levels, batch["intrinsics"], depth, targets, 1)
    b, (gh, gw) = batch["image"].shape[0], batch["grid"]
    assert lidar.shape == (b, LIDAR_WIDTHS[-1], gh, gw)
    assert radar.shape == (b, RADAR_WIDTHS[-1], gh, gw)
    assert [tuple(x.shape[2:]) for x in levels] == [(gh, gw), (gh // 2, gw // 2),
                                                    (gh // 4, gw // 4)]
    assert len(out.layers) == DEC_LAYERS and out.layers[-1].boxes3d.shape[2] == BOX3_ENCODED
    words = (f"lidar {list(lidar.shape)}, radar {list(radar.shape)}, camera "
             f"{[list(x.shape) for x in image]}, neck {[list(x.shape) for x in levels]}, "
             f"queries {list(out.layers[-1].logits.shape)}")
    if out.dn_meta is not None:
        m = out.dn_meta
        words += (f", denoising {m.groups} groups x {m.group_size()} "
                  f"({list(out.dn_layers[-1].boxes.shape)})")
    return words


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iters", type=int, default=5, help="timed repetitions (median reported)")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--batch", type=int, default=4, help="training batch size")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--inputs", default="out/bench/inputs",
                    help="the Rust bench's batches (batch1/, batch<B>/) and params.json")
    ap.add_argument("--synthetic", action="store_true", help="random inputs of the same shapes")
    args = ap.parse_args()
    if not os.path.isabs(args.inputs) and not os.path.exists(args.inputs):
        args.inputs = os.path.join(REPO, args.inputs)

    torch.set_num_threads(args.threads)
    torch.manual_seed(1)
    iters = max(args.iters, 1)
    print(f"PyTorch {torch.__version__}, {torch.get_num_threads()} threads, f32, CPU; "
          f"preset small", flush=True)

    one = get_batch(args, 1, seed=11)
    train_batch = get_batch(args, args.batch, seed=12)
    print(f"  batch 1: {describe(one)}\n  batch {args.batch}: {describe(train_batch)}", flush=True)

    model = build(one)
    params = {name: trainable(part) for name, part in model.parts().items()}
    params["total"] = trainable(model)
    print(f"  shapes: {check_shapes(build(train_batch).train(), train_batch)}", flush=True)

    rust = None
    rust_path = os.path.join(args.inputs, "params.json")
    if os.path.exists(rust_path):
        with open(rust_path) as f:
            rust = json.load(f)
    print("\n| part | PyTorch params | Rust params | |\n|---|---:|---:|---|")
    for name, n in params.items():
        if rust is None or name not in rust:
            other, verdict = "-", ("" if rust is None else "not in params.json")
        else:
            other = f"{rust[name]:,}"
            verdict = "MATCH" if rust[name] == n else f"DIFF {n - rust[name]:+,}"
        print(f"| {name} | {n:,} | {other} | {verdict} |")
    print("(dense: the two dense auxiliary heads, training only; in the total)\n", flush=True)

    print(f"measuring inference at batch 1 ({iters} iters) ...", flush=True)
    model.eval()
    infer_parts = infer_by_part(model, one, iters)
    infer_ms = infer_whole(model, one, iters)
    print(f"measuring the training step at batch {args.batch} ...", flush=True)
    step_ms, phases, loss = train_steps(train_batch, iters)
    print("measuring training per part ...", flush=True)
    train_parts = train_by_part(train_batch, iters)

    print(f"\ninference, batch 1: {infer_ms:.1f} ms (post-processing included)")
    print("| part | " + " | ".join(infer_parts) + " |\n|" + "---:|" * (len(infer_parts) + 1))
    print("| ms | " + " | ".join(f"{v:.2f}" for v in infer_parts.values()) + " |")
    print(f"\ntraining step, batch {args.batch}: {step_ms:.1f} ms "
          f"(forward + losses {phases['forward']:.1f}, backward {phases['backward']:.1f}, "
          f"AdamW {phases['optimizer']:.1f}; last loss {loss:.3f})")
    print("| part, fwd + bwd | " + " | ".join(train_parts) + " |\n|"
          + "---:|" * (len(train_parts) + 1))
    print("| ms | " + " | ".join(f"{v:.1f}" for v in train_parts.values()) + " |")

    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        report = {
            "preset": "small",
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "params": params,
            "infer_ms": infer_ms,
            "infer_parts_ms": infer_parts,
            "train_batch": args.batch,
            "train_step_ms": step_ms,
            "train_phases_ms": phases,
            "train_parts_ms": train_parts,
        }
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
