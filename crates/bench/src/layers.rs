//! Per-layer timings for a side-by-side comparison with PyTorch: 3x3 convolutions (forward and
//! backward), training-mode batch norm, SiLU, batch norm + SiLU (training and inference),
//! multi-scale deformable attention and the YOLOX-PAFPN backbone of a model preset (inference
//! and one AdamW training step).
//!
//! The plain conv, batch-norm and SiLU cases time Burn's own ops; the cases ending in
//! [`KERNELS_SUFFIX`] time what the model runs instead: [`stalefusion_kernels::conv::conv2d`]
//! (one autodiff node with a hand-written backward on Flex) and
//! [`stalefusion_kernels::norm_act::batch_norm_silu`] (batch norm and SiLU fused).
//!
//! `scripts/bench/torch_twin.py` measures the same cases with the same shapes and writes a
//! [`LayerReport`] of its own; [`compare`] pairs the two by case name (a `_kernels` case with
//! the twin's case without the suffix where the twin has none of its own). Timings are medians of
//! repeated runs after a warm-up, each one ending with a device sync so that asynchronous
//! backends are timed to completion.

use std::path::Path;
use std::time::Instant;

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::activation::silu;
use burn::tensor::module::{batch_norm_train, conv2d};
use burn::tensor::ops::ConvOptions;
use serde::{Deserialize, Serialize};
use stalefusion_data::SampleConfig;
use stalefusion_detector::{InputLayout, ModelConfig};
use stalefusion_dino::deform_attn::{LevelShapes, ms_deform_attn, ms_deform_attn_composed};
use stalefusion_kernels::conv::conv_path;
use stalefusion_kernels::norm_act::{batch_norm_silu, batch_norm_silu_composed, norm_act_path};
use stalefusion_sim::config::SimConfig;
use stalefusion_yolox::{YoloxConfig, trainable_params};

use crate::error::BenchError;

/// Channels of the conv, batch-norm and SiLU cases: `[B, 64, 96, 192]` is the stem
/// resolution of the 384x192 camera at 64 channels (wider than YOLOX-nano's 16 there, so that
/// the 3x3 conv is compute-bound rather than overhead-bound).
pub const LAYER_CHANNELS: usize = 64;
/// Spatial size `(H, W)` of the conv, batch-norm and SiLU cases.
pub const LAYER_HW: (usize, usize) = (96, 192);
/// Batch-norm epsilon (YOLOX's).
pub const BN_EPSILON: f64 = 1e-3;
/// Batch-norm momentum of the batch norm + SiLU cases (YOLOX's).
pub const BN_MOMENTUM: f64 = 0.03;
/// Suffix of the cases that time the project kernels (`crates/kernels`) the model runs; the
/// twin measures them under the name without it (see [`compare`]).
pub const KERNELS_SUFFIX: &str = "_kernels";
/// Deformable attention: batch (fixed, as in `crates/dino/benches/deform_attn.rs`).
pub const DEFORM_BATCH: usize = 2;
/// Deformable attention: heads.
pub const DEFORM_HEADS: usize = 8;
/// Deformable attention: channels per head.
pub const DEFORM_CHANNELS: usize = 32;
/// Deformable attention: points per level and head.
pub const DEFORM_POINTS: usize = 4;
/// Deformable attention: value levels `(H, W)`; the queries are their tokens (2688), as in
/// the encoder's self-attention.
pub const DEFORM_LEVELS: [[usize; 2]; 3] = [[32, 64], [16, 32], [8, 16]];
/// Learning rate of the YOLOX training step (its value does not change the cost).
const LEARNING_RATE: f64 = 1e-3;

/// What to measure.
#[derive(Debug, Clone)]
pub struct LayerOptions {
    /// Batch size of every case but deformable attention (fixed at [`DEFORM_BATCH`]).
    pub batch: usize,
    /// Timed repetitions per case (after `warmup` untimed ones); the median is reported.
    pub iters: usize,
    /// Untimed repetitions before the timed ones.
    pub warmup: usize,
    /// Model preset (or model TOML) whose YOLOX backbone is measured.
    pub preset: String,
    /// Only the cases whose name starts with one of these (all when empty).
    pub cases: Vec<String>,
}

impl Default for LayerOptions {
    fn default() -> Self {
        Self {
            batch: 4,
            iters: 5,
            warmup: 1,
            preset: "small".to_string(),
            cases: Vec::new(),
        }
    }
}

/// One measured case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerRecord {
    /// Case name, shared with the PyTorch twin (e.g. `conv3x3_s1_fwd`).
    pub case: String,
    /// The twin's case this one is compared with when it differs from `case` (Burn measures
    /// two deformable-attention implementations against one PyTorch formulation).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub twin: Option<String>,
    /// Shapes and settings, in words.
    #[serde(default)]
    pub shape: String,
    /// Median time, milliseconds.
    pub median_ms: f64,
    /// Fastest time, milliseconds.
    #[serde(default)]
    pub min_ms: f64,
    /// Timed repetitions.
    #[serde(default)]
    pub iters: usize,
}

impl LayerRecord {
    /// The twin's case name this record is compared with.
    pub fn twin_case(&self) -> &str {
        self.twin.as_deref().unwrap_or(&self.case)
    }
}

/// What one framework measured (the JSON that both sides write).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerReport {
    /// `burn` or `pytorch`.
    pub framework: String,
    /// Framework version.
    #[serde(default)]
    pub version: String,
    /// Device or backend.
    #[serde(default)]
    pub device: String,
    /// Worker threads.
    #[serde(default)]
    pub threads: usize,
    /// The processor and the project kernels' instruction set, in words
    /// ([`crate::model::machine_words`]).
    #[serde(default)]
    pub machine: String,
    /// Trainable parameters of the measured YOLOX backbone (checks that the twin mirrors it).
    #[serde(default)]
    pub yolox_params: Option<usize>,
    /// The YOLOX configuration and image, in words.
    #[serde(default)]
    pub yolox: String,
    /// The cases.
    pub records: Vec<LayerRecord>,
}

/// One row of [`compare`].
#[derive(Debug, Clone, PartialEq)]
pub struct ComparisonRow {
    /// Burn's case name.
    pub case: String,
    /// The twin's case it was paired with, if any.
    pub torch_case: Option<String>,
    /// Burn's median, milliseconds.
    pub burn_ms: f64,
    /// The twin's median, milliseconds, when it measured the case.
    pub torch_ms: Option<f64>,
    /// Burn's fastest run, milliseconds.
    pub burn_min_ms: f64,
    /// The twin's fastest run, milliseconds.
    pub torch_min_ms: Option<f64>,
}

impl ComparisonRow {
    /// Burn's median over PyTorch's (above 1: Burn is slower).
    pub fn ratio(&self) -> Option<f64> {
        Self::divide(self.burn_ms, self.torch_ms)
    }

    /// Burn's fastest run over PyTorch's: on a loaded machine the least disturbed runs, a
    /// second view next to [`ratio`](Self::ratio).
    pub fn min_ratio(&self) -> Option<f64> {
        Self::divide(self.burn_min_ms, self.torch_min_ms)
    }

    fn divide(burn: f64, torch: Option<f64>) -> Option<f64> {
        torch.filter(|t| *t > 0.0).map(|t| burn / t)
    }
}

/// The twin's record that `burn` is compared with: the twin's case named
/// [`LayerRecord::twin_case`], else, for a name ending in [`KERNELS_SUFFIX`], the twin's case
/// without the suffix (PyTorch has no project kernels: its own op is the counterpart).
pub fn twin_record<'a>(burn: &LayerRecord, torch: &'a LayerReport) -> Option<&'a LayerRecord> {
    let find = |name: &str| torch.records.iter().find(|t| t.case == name);
    let name = burn.twin_case();
    find(name).or_else(|| name.strip_suffix(KERNELS_SUFFIX).and_then(find))
}

/// Pairs every Burn case with the twin's case of the same name ([`twin_record`]: a `_kernels`
/// case with the twin's case without the suffix where the twin has none of its own).
pub fn compare(burn: &LayerReport, torch: &LayerReport) -> Vec<ComparisonRow> {
    burn.records
        .iter()
        .map(|b| {
            let twin = twin_record(b, torch);
            ComparisonRow {
                case: b.case.clone(),
                torch_case: twin.map(|t| t.case.clone()),
                burn_ms: b.median_ms,
                torch_ms: twin.map(|t| t.median_ms),
                burn_min_ms: b.min_ms,
                torch_min_ms: twin.map(|t| t.min_ms),
            }
        })
        .collect()
}

/// Parses a report; `origin` names its file in errors.
pub fn parse_report(text: &str, origin: &Path) -> Result<LayerReport, BenchError> {
    serde_json::from_str(text).map_err(|source| BenchError::Report {
        path: origin.to_path_buf(),
        source,
    })
}

/// Reads a report written by `stalefusion bench layers --json` or the PyTorch twin.
pub fn read_report(path: &Path) -> Result<LayerReport, BenchError> {
    let text = std::fs::read_to_string(path).map_err(|source| BenchError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    parse_report(&text, path)
}

/// Markdown table of Burn's cases.
pub fn report_table(report: &LayerReport) -> String {
    let mut s = String::from(
        "| case | shape | median (ms) | min (ms) | iters |\n|---|---|---:|---:|---:|\n",
    );
    for r in &report.records {
        s += &format!(
            "| {} | {} | {:.2} | {:.2} | {} |\n",
            r.case, r.shape, r.median_ms, r.min_ms, r.iters
        );
    }
    s
}

/// Markdown table of [`compare`]'s rows, with a caption on the pairing and the parameter
/// counts of both backbones below.
pub fn comparison_table(burn: &LayerReport, torch: &LayerReport) -> String {
    let mut s = format!(
        "| case | Burn {} (ms) | PyTorch {} (ms) | Burn / PyTorch | Burn min (ms) | PyTorch \
         min (ms) | min / min |\n|---|---:|---:|---:|---:|---:|---:|\n",
        burn.device, torch.version
    );
    for row in compare(burn, torch) {
        let opt = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.2}"));
        s += &format!(
            "| {} | {:.2} | {} | {} | {:.2} | {} | {} |\n",
            row.case,
            row.burn_ms,
            opt(row.torch_ms),
            opt(row.ratio()),
            row.burn_min_ms,
            opt(row.torch_min_ms),
            opt(row.min_ratio())
        );
    }
    s += &format!(
        "\nCases ending in `{KERNELS_SUFFIX}` time the project kernels the model runs \
         (crates/kernels); where PyTorch has no case of that name they are compared with its \
         case without the suffix (its own op).\n"
    );
    let count = |n: Option<usize>| n.map_or_else(|| "?".to_string(), |n| n.to_string());
    let verdict = match (burn.yolox_params, torch.yolox_params) {
        (Some(a), Some(b)) if a == b => "equal",
        (Some(_), Some(_)) => "MISMATCH: the twin does not mirror the backbone",
        _ => "not both known",
    };
    s += &format!(
        "YOLOX trainable parameters: Burn {}, PyTorch {} ({verdict}). Threads: Burn {}, \
         PyTorch {}.\n",
        count(burn.yolox_params),
        count(torch.yolox_params),
        burn.threads,
        torch.threads
    );
    s
}

/// The YOLOX backbone of `preset` and the image `(W, H)` it sees: the default rig's first
/// camera, as the simulated samples.
pub fn yolox_of_preset(preset: &str) -> Result<(YoloxConfig, (usize, usize)), BenchError> {
    let sim = SimConfig::default();
    let camera = sim.rig.cameras.first().ok_or(BenchError::NoCamera)?;
    let image = (camera.width as usize, camera.height as usize);
    let layout = InputLayout::from_sample_config(&SampleConfig::default(), image);
    let cfg = ModelConfig::preset_or_file(preset)?.resolve(&layout)?;
    Ok((cfg.backbone, image))
}

/// Trainable parameters of a YOLOX backbone from its channel formula alone (conv weights
/// without bias, batch-norm gamma and beta), independent of the module code: the number the
/// PyTorch twin must reproduce.
pub fn yolox_param_formula(cfg: &YoloxConfig) -> Result<usize, BenchError> {
    let ch = cfg.channels()?;
    let dw = cfg.depthwise;
    let base =
        |cin: usize, cout: usize, k: usize, groups: usize| cout * (cin / groups) * k * k + 2 * cout;
    let spatial = |cin: usize, cout: usize| {
        if dw {
            base(cin, cin, 3, cin) + base(cin, cout, 1, 1)
        } else {
            base(cin, cout, 3, 1)
        }
    };
    // Bottleneck inside a CSP layer: expansion 1.
    let bottleneck = |c: usize| base(c, c, 1, 1) + spatial(c, c);
    let csp = |cin: usize, cout: usize, n: usize| {
        let h = cout / 2;
        2 * base(cin, h, 1, 1) + base(2 * h, cout, 1, 1) + n * bottleneck(h)
    };
    // Three pools plus the identity branch.
    let spp = |cin: usize, cout: usize| base(cin, cin / 2, 1, 1) + base(4 * (cin / 2), cout, 1, 1);
    let (b, n) = (ch.base, ch.base_depth);
    let stage = |cin: usize, cout: usize, depth: usize, with_spp: bool| {
        spatial(cin, cout) + if with_spp { spp(cout, cout) } else { 0 } + csp(cout, cout, depth)
    };
    let darknet = base(4 * cfg.in_channels, b, 3, 1)
        + stage(b, 2 * b, n, false)
        + stage(2 * b, 4 * b, 3 * n, false)
        + stage(4 * b, 8 * b, 3 * n, false)
        + stage(8 * b, 16 * b, n, true);
    let [c3, c4, c5] = ch.out;
    let p = ch.pafpn_depth;
    let pafpn = base(c5, c4, 1, 1)
        + csp(2 * c4, c4, p)
        + base(c4, c3, 1, 1)
        + csp(2 * c3, c3, p)
        + spatial(c3, c3)
        + csp(2 * c3, c4, p)
        + spatial(c4, c4)
        + csp(2 * c4, c5, p);
    Ok(darknet + pafpn)
}

fn sync(device: &Device) -> Result<(), BenchError> {
    device
        .sync()
        .map_err(|e| BenchError::Sync(format!("{e:?}")))
}

fn ms(s: f64) -> f64 {
    s * 1e3
}

fn uniform<const D: usize>(shape: [usize; D], lo: f64, hi: f64, device: &Device) -> Tensor<D> {
    Tensor::random(shape, Distribution::Uniform(lo, hi), device)
}

/// Runs the cases and collects the records; `progress` hears each case's name first.
struct Runner<'a> {
    opts: &'a LayerOptions,
    records: Vec<LayerRecord>,
    progress: &'a dyn Fn(&str),
}

impl Runner<'_> {
    fn wanted(&self, case: &str) -> bool {
        self.opts.cases.is_empty() || self.opts.cases.iter().any(|c| case.starts_with(c.as_str()))
    }

    /// Times `step` (which returns its own elapsed seconds, so that it can leave set-up such as
    /// the forward before a backward-only measurement out).
    fn case(
        &mut self,
        case: &str,
        twin: Option<&str>,
        shape: String,
        mut step: impl FnMut() -> Result<f64, BenchError>,
    ) -> Result<(), BenchError> {
        if !self.wanted(case) {
            return Ok(());
        }
        (self.progress)(case);
        for _ in 0..self.opts.warmup {
            step()?;
        }
        let mut times = (0..self.opts.iters.max(1))
            .map(|_| step())
            .collect::<Result<Vec<f64>, _>>()?;
        times.sort_by(f64::total_cmp);
        self.records.push(LayerRecord {
            case: case.to_string(),
            twin: twin.map(str::to_string),
            shape,
            median_ms: ms(times[times.len() / 2]),
            min_ms: ms(times[0]),
            iters: times.len(),
        });
        Ok(())
    }
}

/// Times `f`, synced.
fn timed(device: &Device, f: impl FnOnce()) -> Result<f64, BenchError> {
    let t = Instant::now();
    f();
    sync(device)?;
    Ok(t.elapsed().as_secs_f64())
}

/// Measures every case on `device` (plain cases there, gradients on its autodiff twin).
pub fn measure_layers(
    opts: &LayerOptions,
    device: &Device,
    progress: &dyn Fn(&str),
) -> Result<LayerReport, BenchError> {
    let ad = device.clone().autodiff();
    device.seed(1);
    ad.seed(1);
    let mut run = Runner {
        opts,
        records: Vec::new(),
        progress,
    };
    let b = opts.batch.max(1);
    let c = LAYER_CHANNELS;
    let (h, w) = LAYER_HW;
    let x = uniform([b, c, h, w], -1.0, 1.0, device);
    let x_ad = x.clone().autodiff();

    conv_cases(&mut run, &x, &x_ad, device, &ad)?;
    batch_norm_cases(&mut run, &x, &x_ad, device, &ad)?;
    batch_norm_silu_cases(&mut run, &x, &x_ad, device, &ad)?;
    silu_cases(&mut run, &x, &x_ad, device, &ad)?;
    drop((x, x_ad));

    deform_attn_cases(&mut run, device, &ad)?;
    yolox_cases(&mut run, opts, device, &ad)?;

    let (cfg, image) = yolox_of_preset(&opts.preset)?;
    Ok(LayerReport {
        framework: "burn".to_string(),
        // The workspace pins `burn = "=0.22.1"`.
        version: "0.22.1".to_string(),
        device: format!("{device:?}"),
        threads: rayon::current_num_threads(),
        machine: crate::model::machine_words(),
        yolox_params: Some(trainable_params(&cfg.init(device))),
        yolox: yolox_words(&cfg, image, b),
        records: run.records,
    })
}

/// 3x3 convolutions at strides 1 and 2, forward and backward, through Burn's `conv2d` and
/// through `stalefusion_kernels`.
fn conv_cases(
    run: &mut Runner<'_>,
    x: &Tensor<4>,
    x_ad: &Tensor<4>,
    device: &Device,
    ad: &Device,
) -> Result<(), BenchError> {
    let [b, c, h, w] = x.dims();
    // Convolutions: no bias, as every YOLOX conv (the batch norm after it removes one).
    for stride in [1, 2] {
        let weight = uniform([c, c, 3, 3], -0.05, 0.05, device);
        let options = ConvOptions::new([stride, stride], [1, 1], [1, 1], 1);
        let shape = format!("[{b}, {c}, {h}, {w}] -> {c}, 3x3, stride {stride}, no bias");
        run.case(
            &format!("conv3x3_s{stride}_fwd"),
            None,
            shape.clone(),
            || {
                timed(device, || {
                    std::hint::black_box(conv2d(x.clone(), weight.clone(), None, options.clone()));
                })
            },
        )?;
        let weight_ad = weight.clone().autodiff().require_grad();
        let x_grad = x_ad.clone().require_grad();
        run.case(
            &format!("conv3x3_s{stride}_bwd"),
            None,
            format!("{shape}; grads of input and weight (forward untimed)"),
            || {
                let loss = conv2d(x_grad.clone(), weight_ad.clone(), None, options.clone()).sum();
                sync(ad)?;
                timed(ad, || {
                    let grads = loss.backward();
                    std::hint::black_box((x_grad.grad(&grads), weight_ad.grad(&grads)));
                })
            },
        )?;

        // The same convolution as the model runs it in training: `stalefusion_kernels`'
        // `conv2d` on the autodiff device (on a plain device it is `Conv2d::forward`, the
        // same op as `conv3x3_s*_fwd`), the weight a parameter that requires its gradient.
        let conv = conv3x3_module(c, stride, &weight_ad);
        let kernel_shape = format!(
            "{shape}; stalefusion_kernels::conv::conv2d ({:?} path), autodiff device",
            conv_path()
        );
        run.case(
            &format!("conv3x3_s{stride}_fwd{KERNELS_SUFFIX}"),
            None,
            format!("{kernel_shape}, input and weight require grads"),
            || {
                timed(ad, || {
                    std::hint::black_box(stalefusion_kernels::conv::conv2d(&conv, x_grad.clone()));
                })
            },
        )?;
        run.case(
            &format!("conv3x3_s{stride}_bwd{KERNELS_SUFFIX}"),
            None,
            format!("{kernel_shape}; grads of input and weight (forward untimed)"),
            || {
                let loss = stalefusion_kernels::conv::conv2d(&conv, x_grad.clone()).sum();
                sync(ad)?;
                timed(ad, || {
                    let grads = loss.backward();
                    std::hint::black_box((x_grad.grad(&grads), conv.weight.grad(&grads)));
                })
            },
        )?;
    }
    Ok(())
}

/// Batch norm with batch statistics, forward and forward + backward.
fn batch_norm_cases(
    run: &mut Runner<'_>,
    x: &Tensor<4>,
    x_ad: &Tensor<4>,
    device: &Device,
    ad: &Device,
) -> Result<(), BenchError> {
    let [b, c, h, w] = x.dims();
    // Batch norm with batch statistics (what training computes).
    let gamma = uniform([c], 0.5, 1.5, device);
    let beta = uniform([c], -0.5, 0.5, device);
    let shape = format!("[{b}, {c}, {h}, {w}], training mode, eps {BN_EPSILON}");
    run.case("batchnorm_fwd", None, shape.clone(), || {
        timed(device, || {
            let out = batch_norm_train(x.clone(), gamma.clone(), beta.clone(), BN_EPSILON);
            std::hint::black_box(out.output);
        })
    })?;
    {
        let x = x_ad.clone().require_grad();
        let gamma = gamma.clone().autodiff().require_grad();
        let beta = beta.clone().autodiff().require_grad();
        run.case(
            "batchnorm_fwd_bwd",
            None,
            format!("{shape}; grads of input, gamma, beta"),
            || {
                timed(ad, || {
                    let out = batch_norm_train(x.clone(), gamma.clone(), beta.clone(), BN_EPSILON);
                    let grads = out.output.sum().backward();
                    std::hint::black_box((x.grad(&grads), gamma.grad(&grads), beta.grad(&grads)));
                })
            },
        )?;
    }
    Ok(())
}

/// SiLU, forward and forward + backward.
fn silu_cases(
    run: &mut Runner<'_>,
    x: &Tensor<4>,
    x_ad: &Tensor<4>,
    device: &Device,
    ad: &Device,
) -> Result<(), BenchError> {
    let [b, c, h, w] = x.dims();

    // SiLU.
    let shape = format!("[{b}, {c}, {h}, {w}]");
    run.case("silu_fwd", None, shape.clone(), || {
        timed(device, || {
            std::hint::black_box(silu(x.clone()));
        })
    })?;
    {
        let x = x_ad.clone().require_grad();
        run.case(
            "silu_fwd_bwd",
            None,
            format!("{shape}; grad of input"),
            || {
                timed(ad, || {
                    let grads = silu(x.clone()).sum().backward();
                    std::hint::black_box(x.grad(&grads));
                })
            },
        )?;
    }
    Ok(())
}

/// A 3x3 convolution without bias, padding 1, whose weight is `weight` (as YOLOX's `BaseConv`).
fn conv3x3_module(c: usize, stride: usize, weight: &Tensor<4>) -> Conv2d {
    let mut conv = Conv2dConfig::new([c, c], [3, 3])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .with_bias(false)
        .init(&weight.device());
    conv.weight = Param::from_tensor(weight.clone());
    conv
}

/// Batch norm + SiLU as in every YOLOX `BaseConv`, by Burn's composed ops
/// ([`batch_norm_silu_composed`]: `BatchNorm::forward`, then SiLU) and by the fused kernel the
/// model runs ([`batch_norm_silu`]), in training (batch statistics, running-statistic
/// updates, gradients of input, gamma and beta) and in inference (running statistics).
fn batch_norm_silu_cases(
    run: &mut Runner<'_>,
    x: &Tensor<4>,
    x_ad: &Tensor<4>,
    device: &Device,
    ad: &Device,
) -> Result<(), BenchError> {
    let [b, c, h, w] = x.dims();
    let config = BatchNormConfig::new(c)
        .with_epsilon(BN_EPSILON)
        .with_momentum(BN_MOMENTUM);
    type Op = fn(&BatchNorm, Tensor<4>) -> Tensor<4>;
    let ops = |name: &str| {
        [
            (name.to_string(), batch_norm_silu_composed as Op),
            (format!("{name}{KERNELS_SUFFIX}"), batch_norm_silu as Op),
        ]
    };
    let path = norm_act_path();
    let words = |name: &str| {
        if name.ends_with(KERNELS_SUFFIX) {
            format!("stalefusion_kernels::norm_act::batch_norm_silu ({path:?} path)")
        } else {
            "BatchNorm::forward + SiLU".to_string()
        }
    };

    let norm = config.init(ad);
    let x_grad = x_ad.clone().require_grad();
    for (name, op) in ops("batchnorm_silu_fwd_bwd") {
        run.case(
            &name,
            None,
            format!(
                "[{b}, {c}, {h}, {w}], training mode, eps {BN_EPSILON}, momentum {BN_MOMENTUM}; \
                 {}; grads of input, gamma, beta",
                words(&name)
            ),
            || {
                timed(ad, || {
                    let grads = op(&norm, x_grad.clone()).sum().backward();
                    std::hint::black_box((
                        x_grad.grad(&grads),
                        norm.gamma.grad(&grads),
                        norm.beta.grad(&grads),
                    ));
                })
            },
        )?;
    }

    // A plain device runs batch norm with the running statistics (eval mode). The fused op
    // works in place on an input it owns alone, as a convolution's output in the model: each
    // run gets a fresh copy of `x`, made untimed.
    let norm = config.init(device);
    for (name, op) in ops("batchnorm_silu_fwd_eval") {
        run.case(
            &name,
            None,
            format!(
                "[{b}, {c}, {h}, {w}], eval mode (running statistics), eps {BN_EPSILON}; {}; \
                 input owned (fresh copy per run, untimed)",
                words(&name)
            ),
            || {
                let input = x.clone().add_scalar(0.0);
                sync(device)?;
                timed(device, || {
                    std::hint::black_box(op(&norm, input));
                })
            },
        )?;
    }
    Ok(())
}

fn yolox_words(cfg: &YoloxConfig, (w, h): (usize, usize), b: usize) -> String {
    format!(
        "YOLOX depth {}, width {}, depthwise {}, image [{b}, {}, {h}, {w}]",
        cfg.depth, cfg.width, cfg.depthwise, cfg.in_channels
    )
}

fn deform_attn_cases(run: &mut Runner<'_>, device: &Device, ad: &Device) -> Result<(), BenchError> {
    let shapes = LevelShapes::new(DEFORM_LEVELS.to_vec());
    let (b, m, ch, p) = (DEFORM_BATCH, DEFORM_HEADS, DEFORM_CHANNELS, DEFORM_POINTS);
    let (s, l) = (shapes.num_tokens(), shapes.num_levels());
    let q = s;
    // Locations a little beyond the map exercise the zero padding; weights sum to about 1.
    let value = uniform([b, s, m, ch], -1.0, 1.0, device);
    let loc = uniform([b, q, m, l, p, 2], -0.05, 1.05, device);
    let attn = uniform([b, q, m, l, p], 0.0, 2.0 / (l * p) as f64, device);
    let shape =
        format!("B {b}, {m} heads x {ch} ch, {q} queries, levels {DEFORM_LEVELS:?} x {p} points");
    type Op = fn(Tensor<4>, &LevelShapes, Tensor<6>, Tensor<5>) -> Tensor<3>;
    // `ms_deform_attn` is what the model runs: the fused kernel on Flex.
    for (name, op) in [
        ("deform_attn", ms_deform_attn as Op),
        ("deform_attn_composed", ms_deform_attn_composed as Op),
    ] {
        run.case(
            &format!("{name}_fwd"),
            Some("deform_attn_fwd"),
            shape.clone(),
            || {
                timed(device, || {
                    std::hint::black_box(op(value.clone(), &shapes, loc.clone(), attn.clone()));
                })
            },
        )?;
        let value = value.clone().autodiff().require_grad();
        let loc = loc.clone().autodiff().require_grad();
        let attn = attn.clone().autodiff().require_grad();
        run.case(
            &format!("{name}_fwd_bwd"),
            Some("deform_attn_fwd_bwd"),
            format!("{shape}; grads of value, locations, weights"),
            || {
                timed(ad, || {
                    let out = op(value.clone(), &shapes, loc.clone(), attn.clone());
                    let grads = out.sum().backward();
                    std::hint::black_box((value.grad(&grads), loc.grad(&grads), attn.grad(&grads)));
                })
            },
        )?;
    }
    Ok(())
}

fn yolox_cases(
    run: &mut Runner<'_>,
    opts: &LayerOptions,
    device: &Device,
    ad: &Device,
) -> Result<(), BenchError> {
    if !run.wanted("yolox_fwd") && !run.wanted("yolox_train_step") {
        return Ok(());
    }
    let (cfg, image) = yolox_of_preset(&opts.preset)?;
    let b = opts.batch.max(1);
    let words = yolox_words(&cfg, image, b);
    let (w, h) = image;
    let x = uniform([b, cfg.in_channels, h, w], 0.0, 1.0, device);
    // A plain device runs batch norm with running statistics (eval mode).
    let model = cfg.init(device);
    run.case("yolox_fwd", None, format!("{words}, eval mode"), || {
        timed(device, || {
            std::hint::black_box(model.forward(x.clone()));
        })
    })?;
    drop(model);

    let mut model = Some(cfg.init(ad));
    let mut optim = AdamWConfig::new().init();
    let x = x.autodiff();
    run.case(
        "yolox_train_step",
        None,
        format!("{words}; loss = sum of the 3 outputs' means, backward, AdamW"),
        || {
            let mut step = None;
            let t = timed(ad, || {
                let Some(m) = model.take() else { return };
                let out = m.forward(x.clone());
                let loss = out.s8.mean() + out.s16.mean() + out.s32.mean();
                let grads = GradientsParams::from_grads(loss.backward(), &m);
                step = Some(optim.step(LEARNING_RATE, m, grads));
            })?;
            model = step;
            Ok(t)
        },
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use stalefusion_yolox::YoloxPreset;

    #[test]
    fn yolox_param_formula_matches_the_module() {
        let device = Device::flex();
        for preset in YoloxPreset::ALL {
            let cfg = preset.config();
            assert_eq!(
                yolox_param_formula(&cfg).unwrap(),
                trainable_params(&cfg.init(&device)),
                "{preset:?}"
            );
        }
        // The small preset measures YOLOX-nano on the rig's 384x192 camera.
        let (cfg, image) = yolox_of_preset("small").unwrap();
        assert_eq!((cfg.width, cfg.depthwise, image), (0.25, true, (384, 192)));
        assert_eq!(yolox_param_formula(&cfg).unwrap(), 807_392);
    }

    #[test]
    fn comparison_pairs_cases_and_divides() {
        let burn = LayerReport {
            framework: "burn".into(),
            version: "0.22.1".into(),
            device: "flex".into(),
            threads: 2,
            machine: String::new(),
            yolox_params: Some(10),
            yolox: String::new(),
            records: vec![
                LayerRecord {
                    case: "silu_fwd".into(),
                    twin: None,
                    shape: String::new(),
                    median_ms: 3.0,
                    min_ms: 2.5,
                    iters: 5,
                },
                LayerRecord {
                    case: "deform_attn_composed_fwd".into(),
                    twin: Some("deform_attn_fwd".into()),
                    shape: String::new(),
                    median_ms: 8.0,
                    min_ms: 8.0,
                    iters: 5,
                },
                // No `batchnorm_silu_fwd_bwd_kernels` in the twin: paired with its plain case.
                LayerRecord {
                    case: "batchnorm_silu_fwd_bwd_kernels".into(),
                    twin: None,
                    shape: String::new(),
                    median_ms: 6.0,
                    min_ms: 5.0,
                    iters: 5,
                },
                // The twin's exact name wins over the suffix rule.
                LayerRecord {
                    case: "conv3x3_s1_fwd_kernels".into(),
                    twin: None,
                    shape: String::new(),
                    median_ms: 4.0,
                    min_ms: 4.0,
                    iters: 5,
                },
                // Neither `silu_bwd_kernels` nor `silu_bwd` in the twin.
                LayerRecord {
                    case: "silu_bwd_kernels".into(),
                    twin: None,
                    shape: String::new(),
                    median_ms: 1.0,
                    min_ms: 1.0,
                    iters: 5,
                },
                LayerRecord {
                    case: "only_burn".into(),
                    twin: None,
                    shape: String::new(),
                    median_ms: 1.0,
                    min_ms: 1.0,
                    iters: 5,
                },
            ],
        };
        // What the PyTorch twin writes (extra fields are ignored, missing ones default).
        let torch = parse_report(
            r#"{"framework": "pytorch", "version": "2.15.0", "threads": 2, "yolox_params": 11,
                "extra": true,
                "records": [{"case": "silu_fwd", "median_ms": 1.5},
                            {"case": "deform_attn_fwd", "median_ms": 2.0, "min_ms": 1.9},
                            {"case": "batchnorm_silu_fwd_bwd", "median_ms": 3.0, "min_ms": 2.0},
                            {"case": "conv3x3_s1_fwd", "median_ms": 1.0, "min_ms": 1.0},
                            {"case": "conv3x3_s1_fwd_kernels", "median_ms": 2.0, "min_ms": 2.0},
                            {"case": "silu_bwd_kernelsx", "median_ms": 2.0}]}"#,
            Path::new("torch.json"),
        )
        .unwrap();
        let rows = compare(&burn, &torch);
        let ratios: Vec<Option<f64>> = rows.iter().map(ComparisonRow::ratio).collect();
        assert_eq!(
            ratios,
            [Some(2.0), Some(4.0), Some(2.0), Some(2.0), None, None]
        );
        let paired: Vec<Option<&str>> = rows.iter().map(|r| r.torch_case.as_deref()).collect();
        assert_eq!(
            paired,
            [
                Some("silu_fwd"),
                Some("deform_attn_fwd"),
                Some("batchnorm_silu_fwd_bwd"),
                Some("conv3x3_s1_fwd_kernels"),
                None,
                None
            ]
        );
        // A missing `min_ms` reads as 0 and gives no ratio rather than infinity.
        let min_ratios: Vec<Option<f64>> = rows.iter().map(ComparisonRow::min_ratio).collect();
        assert_eq!(
            min_ratios,
            [None, Some(8.0 / 1.9), Some(2.5), Some(2.0), None, None]
        );
        let table = comparison_table(&burn, &torch);
        assert!(
            table.contains("| silu_fwd | 3.00 | 1.50 | 2.00 | 2.50 | 0.00 | - |"),
            "{table}"
        );
        assert!(
            table.contains("| only_burn | 1.00 | - | - | 1.00 | - | - |"),
            "{table}"
        );
        assert!(
            table.contains(
                "| batchnorm_silu_fwd_bwd_kernels | 6.00 | 3.00 | 2.00 | 5.00 | 2.00 | 2.50 |"
            ),
            "{table}"
        );
        assert!(table.contains("without the suffix"), "{table}");
        assert!(table.contains("MISMATCH"), "{table}");

        let err = parse_report(r#"{"records": 3}"#, Path::new("out/torch.json")).unwrap_err();
        assert!(err.to_string().contains("out/torch.json"), "{err}");
        let missing = read_report(Path::new("/nonexistent/torch.json")).unwrap_err();
        assert!(
            missing.to_string().contains("/nonexistent/torch.json"),
            "{missing}"
        );
    }
}
