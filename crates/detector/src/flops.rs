//! FLOPs of one forward pass per frame, counted from the layer shapes.
//!
//! Convention: one multiply-add is 2 FLOPs; convolutions, linear layers, attention matrix
//! products and the deformable-attention bilinear sampling are counted; normalization,
//! activations, pooling and additions are not (they are a few percent of the total and
//! memory-bound). The count mirrors the architecture from its config; a test checks the
//! mirror against the model by comparing the weights it implies with the model's parameter
//! count, layer type by layer type.

use crate::config::DetectorConfig;

/// Multiply-adds and weights of the layers of one part.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Count {
    /// Multiply-adds per frame.
    pub macs: f64,
    /// Weights of the counted layers (convolution kernels and linear matrices, no biases):
    /// the check that the count mirrors the model.
    pub weights: f64,
}

impl Count {
    /// FLOPs (2 per multiply-add), in units of 10^9.
    pub fn gflops(&self) -> f64 {
        2.0 * self.macs / 1e9
    }

    fn add(&mut self, other: Count) {
        self.macs += other.macs;
        self.weights += other.weights;
    }
}

/// A `k x k` convolution with `groups` over an output of `hw` positions.
fn conv(cin: usize, cout: usize, k: usize, groups: usize, hw: usize) -> Count {
    let w = (cin / groups * cout * k * k) as f64;
    Count {
        macs: w * hw as f64,
        weights: w,
    }
}

/// A linear layer applied to `n` vectors.
fn linear(cin: usize, cout: usize, n: usize) -> Count {
    let w = (cin * cout) as f64;
    Count {
        macs: w * n as f64,
        weights: w,
    }
}

/// The FLOP count per part of the detector for one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FlopsReport {
    /// LiDAR PointPillar encoder.
    pub lidar: Count,
    /// Radar PointPillar encoder.
    pub radar: Count,
    /// YOLOX-PAFPN image backbone.
    pub backbone: Count,
    /// Dynamic fusion + FPN.
    pub neck: Count,
    /// DINO head (input projections, encoder, query selection, decoder, heads), without
    /// denoising queries (inference).
    pub head: Count,
}

impl FlopsReport {
    /// The whole model.
    pub fn total(&self) -> Count {
        let mut t = Count::default();
        for c in [self.lidar, self.radar, self.backbone, self.neck, self.head] {
            t.add(c);
        }
        t
    }
}

/// Counts one frame of `cfg` (batch 1; point encoders at full pillar occupancy, as they run
/// dense).
pub fn count(cfg: &DetectorConfig) -> FlopsReport {
    FlopsReport {
        lidar: pillars(&cfg.lidar),
        radar: pillars(&cfg.radar),
        backbone: yolox(cfg),
        neck: neck(cfg),
        head: head(cfg),
    }
}

fn pillars(cfg: &stalefusion_pillars::PillarEncoderConfig) -> Count {
    // Per point slot: the slots per pillar belong to the data config, see
    // [`count_with_points`].
    let mut c = Count::default();
    let mut cin = cfg.in_features;
    for &w in &cfg.widths {
        c.add(linear(cin, w, cfg.num_pillars()));
        cin = w;
    }
    c
}

/// [`count`] with the point encoders run over `lidar_points` and `radar_points` slots per
/// pillar (the data config's points per pillar).
pub fn count_with_points(
    cfg: &DetectorConfig,
    lidar_points: usize,
    radar_points: usize,
) -> FlopsReport {
    let mut r = count(cfg);
    r.lidar.macs *= lidar_points as f64;
    r.radar.macs *= radar_points as f64;
    r
}

fn yolox(cfg: &DetectorConfig) -> Count {
    let y = &cfg.backbone;
    let Ok(ch) = y.channels() else {
        return Count::default();
    };
    let dw = y.depthwise;
    let (h, w) = (cfg.layout.image_height, cfg.layout.image_width);
    let hw = |stride: usize| (h / stride) * (w / stride);
    let base_conv = |cin, cout, k, hw| conv(cin, cout, k, 1, hw);
    let groups_conv = |cin, cout, k, g, hw| conv(cin, cout, k, g, hw);
    // SpatialConv: plain k x k, or depthwise k x k then pointwise 1 x 1.
    let spatial = |cin: usize, cout: usize, k: usize, hw: usize| -> Count {
        if dw {
            let mut c = groups_conv(cin, cin, k, cin, hw);
            c.add(base_conv(cin, cout, 1, hw));
            c
        } else {
            base_conv(cin, cout, k, hw)
        }
    };
    let csp = |cin: usize, cout: usize, depth: usize, hw: usize| -> Count {
        let hidden = cout / 2;
        let mut c = base_conv(cin, hidden, 1, hw);
        c.add(base_conv(cin, hidden, 1, hw));
        c.add(base_conv(2 * hidden, cout, 1, hw));
        for _ in 0..depth {
            c.add(base_conv(hidden, hidden, 1, hw));
            c.add(spatial(hidden, hidden, 3, hw));
        }
        c
    };
    let b = ch.base;
    let n = ch.base_depth;
    let mut c = Count::default();
    // Stem: Focus (space-to-depth, 3x3 conv) at stride 2.
    c.add(base_conv(4 * y.in_channels, b, 3, hw(2)));
    let stages = [
        (b, 2 * b, n, 4, false),
        (2 * b, 4 * b, 3 * n, 8, false),
        (4 * b, 8 * b, 3 * n, 16, false),
        (8 * b, 16 * b, n, 32, true),
    ];
    for (cin, cout, depth, stride, spp) in stages {
        c.add(spatial(cin, cout, 3, hw(stride)));
        if spp {
            let hidden = cout / 2;
            c.add(base_conv(cout, hidden, 1, hw(stride)));
            c.add(base_conv(4 * hidden, cout, 1, hw(stride)));
        }
        c.add(csp(cout, cout, depth, hw(stride)));
    }
    // PAFPN.
    let [c3, c4, c5] = ch.out;
    let pn = ch.pafpn_depth;
    c.add(base_conv(c5, c4, 1, hw(32)));
    c.add(csp(2 * c4, c4, pn, hw(16)));
    c.add(base_conv(c4, c3, 1, hw(16)));
    c.add(csp(2 * c3, c3, pn, hw(8)));
    c.add(spatial(c3, c3, 3, hw(16)));
    c.add(csp(2 * c3, c4, pn, hw(16)));
    c.add(spatial(c4, c4, 3, hw(32)));
    c.add(csp(2 * c4, c5, pn, hw(32)));
    c
}

fn neck(cfg: &DetectorConfig) -> Count {
    let n = &cfg.neck;
    let (h, w) = cfg.layout.grid();
    let hw = [h * w, (h / 2) * (w / 2), (h / 4) * (w / 4)];
    let cin = n.lidar_channels + n.radar_channels + n.camera_channels[0];
    let mut c = conv(cin, n.fused_channels, 3, 1, hw[0]);
    c.add(conv(n.fused_channels, n.fused_channels, 1, 1, 1));
    let fpn_in = [n.fused_channels, n.camera_channels[1], n.camera_channels[2]];
    for (i, &cin) in fpn_in.iter().enumerate() {
        c.add(conv(cin, n.out_channels, 1, 1, hw[i]));
        c.add(conv(n.out_channels, n.out_channels, 3, 1, hw[i]));
    }
    c
}

/// Token counts of the head's levels: the three FPN levels, then each extra level halves
/// (rounding up, as a stride-2 3x3 convolution with padding 1 does).
pub fn level_sizes(cfg: &DetectorConfig) -> Vec<(usize, usize)> {
    let (h, w) = cfg.layout.grid();
    let mut sizes = vec![
        (h, w),
        (h.div_ceil(2), w.div_ceil(2)),
        (h.div_ceil(4), w.div_ceil(4)),
    ];
    while sizes.len() < cfg.head.num_levels {
        let &(h, w) = sizes.last().unwrap_or(&(1, 1));
        sizes.push((h.div_ceil(2), w.div_ceil(2)));
    }
    sizes.truncate(cfg.head.num_levels.max(1));
    sizes
}

/// One deformable attention block over `queries` queries: offsets and weights from the
/// query, value projection over the `tokens`, bilinear sampling (4 taps per point), output
/// projection.
fn deform_attn(
    d: usize,
    heads: usize,
    levels: usize,
    points: usize,
    queries: usize,
    tokens: usize,
) -> Count {
    let mut c = linear(d, heads * levels * points * 2, queries);
    c.add(linear(d, heads * levels * points, queries));
    c.add(linear(d, d, tokens));
    c.add(linear(d, d, queries));
    // Bilinear sampling and weighting: 4 taps per point, each a multiply-add per channel.
    c.macs += (queries * levels * points * 4 * d) as f64;
    c
}

fn ffn(d: usize, hidden: usize, n: usize) -> Count {
    let mut c = linear(d, hidden, n);
    c.add(linear(hidden, d, n));
    c
}

fn mlp(din: usize, hidden: usize, dout: usize, layers: usize, n: usize) -> Count {
    let mut c = Count::default();
    let mut cin = din;
    for i in 0..layers {
        let cout = if i + 1 == layers { dout } else { hidden };
        c.add(linear(cin, cout, n));
        cin = cout;
    }
    c
}

fn head(cfg: &DetectorConfig) -> Count {
    let h = &cfg.head;
    let d = h.d_model;
    let sizes = level_sizes(cfg);
    let tokens: usize = sizes.iter().map(|(a, b)| a * b).sum();
    let q = h.num_queries.min(tokens);
    let k = h.num_classes;
    let mut c = Count::default();
    // Input projections: 1x1 convs on the FPN levels, 3x3 stride-2 convs for the extras.
    for (i, &(lh, lw)) in sizes.iter().enumerate() {
        if i < h.num_input_levels {
            c.add(conv(h.in_channels, d, 1, 1, lh * lw));
        } else {
            let cin = if i == h.num_input_levels {
                h.in_channels
            } else {
                d
            };
            c.add(conv(cin, d, 3, 1, lh * lw));
        }
    }
    let (m, l, p) = (h.num_heads, h.num_levels, h.num_points);
    for _ in 0..h.enc_layers {
        c.add(deform_attn(d, m, l, p, tokens, tokens));
        c.add(ffn(d, h.ffn_dim, tokens));
    }
    // Query selection: memory projection, class head and box MLP over every token.
    c.add(linear(d, d, tokens));
    c.add(linear(d, k, tokens));
    c.add(mlp(d, d, 4, 3, tokens));
    for _ in 0..h.dec_layers {
        // Query positional MLP from the sine embedding of the 4D box (2d -> d -> d).
        c.add(mlp(2 * d, d, d, 2, q));
        // Self-attention: q, k, v, output projections and the two matrix products.
        c.add(linear(d, d, q));
        c.add(linear(d, d, q));
        c.add(linear(d, d, q));
        c.add(linear(d, d, q));
        c.macs += 2.0 * (q * q * d) as f64;
        c.add(deform_attn(d, m, l, p, q, tokens));
        c.add(ffn(d, h.ffn_dim, q));
        // Heads: class, 2D box MLP, 3D box MLP.
        c.add(linear(d, k, q));
        c.add(mlp(d, d, 4, 3, q));
        c.add(mlp(d, d, stalefusion_dino::BOX3_ENCODED, 3, q));
    }
    c
}
