//! Whole-model figures per preset: parameters, FLOPs per frame, inference latency at batch 1
//! and the training step (forward, backward, AdamW) at a batch size, on real simulated
//! samples. Timings are medians over repeated runs after a warm-up.

use std::time::Instant;

use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use stalefusion_data::{Dataset, Sample, SampleBatch, SampleConfig, to_tensors};
use stalefusion_detector::{
    Detector, DetectorConfig, ForwardOptions, InputLayout, ModelConfig, flops, image_targets,
};
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::simulate_segment;

use crate::error::BenchError;

/// What one preset measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelFigures {
    /// Preset name.
    pub preset: String,
    /// Image size `(W, H)`.
    pub image: (usize, usize),
    /// Whether points carried the `dt` feature.
    pub dt_feature: bool,
    /// Trainable parameters.
    pub params: usize,
    /// Trainable parameters per part: LiDAR encoder, radar encoder, image backbone, fusion
    /// neck, DINO head, dense auxiliary heads (training only).
    pub params_parts: [usize; 6],
    /// GFLOPs of one frame's forward pass (dense pillars included).
    pub gflops: f64,
    /// GFLOPs per part: LiDAR encoder, radar encoder, image backbone, fusion neck, head.
    pub gflops_parts: [f64; 5],
    /// Median forward time at batch 1 (inference, post-processing included), seconds.
    pub infer_s: f64,
    /// Batch size of the training step.
    pub train_batch: usize,
    /// Median training step (forward, losses, backward, AdamW) at `train_batch`, seconds.
    pub train_step_s: f64,
    /// Median inference time per part at batch 1, seconds: LiDAR encoder, radar encoder,
    /// image backbone, fusion neck, DINO head, post-processing.
    pub infer_parts_s: [f64; 6],
    /// Median training step per phase, seconds: forward + losses (matching included),
    /// backward, optimizer.
    pub train_parts_s: [f64; 3],
    /// Median forward + backward of each part alone at `train_batch`, seconds: LiDAR
    /// encoder, radar encoder, image backbone, fusion neck (on the encoders' detached
    /// outputs, the sum of its outputs as the loss), DINO head with its real losses (on the
    /// neck's detached outputs). The parts' sum is less than the step: the step also builds
    /// targets, runs the dense heads and frees the graph.
    pub train_by_part_s: [f64; 5],
    /// Peak resident memory of the process while running inference, bytes (Linux only):
    /// the high-water mark is reset before the inference runs, so it holds what the process
    /// held then (the model, the samples) plus the peak of inference.
    pub infer_peak_rss: Option<u64>,
    /// Peak resident memory while training, bytes (Linux only), reset the same way before
    /// the training model is built.
    pub train_peak_rss: Option<u64>,
}

impl ModelFigures {
    /// Achieved GFLOP/s of inference.
    pub fn infer_gflops_per_s(&self) -> f64 {
        self.gflops / self.infer_s
    }

    /// Achieved GFLOP/s of training, counting backward as twice the forward (the usual
    /// estimate).
    pub fn train_gflops_per_s(&self) -> f64 {
        3.0 * self.gflops * self.train_batch as f64 / self.train_step_s
    }
}

/// Resets the process's resident-memory high-water mark to its current resident size, so a
/// later [`peak_rss`] covers only what runs in between. Linux only; elsewhere a no-op.
pub fn reset_peak_rss() {
    // "5" clears the peak RSS (Documentation/filesystems/proc.rst, /proc/pid/clear_refs).
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// The process's resident-memory high-water mark in bytes (`VmHWM`), where the OS reports it.
pub fn peak_rss() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm(&status)
}

fn parse_vm_hwm(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line
        .trim_start_matches("VmHWM:")
        .trim()
        .strip_suffix("kB")?
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

/// The machine in words for a benchmark's header: the processor as the OS names it, the
/// worker threads and the instruction set the project's kernels run (which `STALEFUSION_ISA`
/// can cap), e.g. `AMD EPYC, 2 threads, kernels on AVX2`.
pub fn machine_words() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| parse_cpu_name(&info))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    format!(
        "{cpu}, {} threads, kernels on {}",
        rayon::current_num_threads(),
        stalefusion_kernels::isa::active_isa()
    )
}

fn parse_cpu_name(cpuinfo: &str) -> Option<String> {
    let line = cpuinfo.lines().find(|l| l.starts_with("model name"))?;
    let name = line.split_once(':')?.1.split_whitespace();
    Some(name.collect::<Vec<_>>().join(" ")).filter(|n| !n.is_empty())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Loader throughput over the bench segment in `dir` (written by [`bench_samples`]): samples
/// per second assembled and batched by `workers` threads, over `batches` batches of
/// `batch_size`.
pub fn loader_samples_per_s(
    dir: &std::path::Path,
    cfg: SampleConfig,
    batch_size: usize,
    workers: usize,
    batches: usize,
    device: &Device,
) -> Result<f64, BenchError> {
    use std::sync::Arc;
    let ds = Arc::new(Dataset::open(&[dir.join("bench.mcap")], cfg)?);
    let loader_cfg = stalefusion_data::LoaderConfig {
        batch_size,
        workers,
        ..stalefusion_data::LoaderConfig::default()
    };
    let t = Instant::now();
    let mut n = 0usize;
    let mut epoch = 0;
    while n < batches * batch_size {
        let loader = stalefusion_data::Loader::new(ds.clone(), loader_cfg.clone(), epoch)?;
        for b in loader {
            let batch = to_tensors(&b.samples, device)?;
            std::hint::black_box(batch);
            n += b.samples.len();
            if n >= batches * batch_size {
                break;
            }
        }
        epoch += 1;
    }
    Ok(n as f64 / t.elapsed().as_secs_f64())
}

/// Simulates a short segment of the default rig into `dir` and returns `n` samples assembled
/// with `cfg`, the busiest first.
pub fn bench_samples(
    dir: &std::path::Path,
    n: usize,
    cfg: SampleConfig,
) -> Result<Vec<Sample>, BenchError> {
    let sim = SimConfig {
        duration_s: 1.0,
        segments: 1,
        seed: 1,
        ..SimConfig::default()
    };
    let path = dir.join("bench.mcap");
    simulate_segment(&sim, 0, &path, &|_| {})?;
    let ds = Dataset::open(&[&path], cfg)?;
    let mut samples: Vec<Sample> = (0..ds.len())
        .filter_map(|i| ds.sample_at(i, 0, 0).ok())
        .collect();
    samples.sort_by_key(|s| std::cmp::Reverse(s.targets.len()));
    samples.truncate(n);
    if samples.len() < n {
        return Err(BenchError::TooFewSamples {
            got: samples.len(),
            want: n,
        });
    }
    Ok(samples)
}

/// Measures `preset` on `samples` (the first one for inference, the first `train_batch` for
/// the training step), `iters` timed repetitions each.
pub fn measure(
    preset: &str,
    samples: &[Sample],
    sample_cfg: &SampleConfig,
    train_batch: usize,
    iters: usize,
    device: &Device,
) -> Result<ModelFigures, BenchError> {
    let image = (
        samples[0].image.width as usize,
        samples[0].image.height as usize,
    );
    let layout = InputLayout::from_sample_config(sample_cfg, image);
    let model_cfg = ModelConfig::preset_or_file(preset)?.resolve(&layout)?;
    let report = flops::count_with_points(
        &model_cfg,
        sample_cfg.lidar_points_per_pillar,
        sample_cfg.radar_points_per_pillar,
    );
    device.seed(1);
    let model = model_cfg.init(device);
    let params = stalefusion_yolox::trainable_params(&model);
    let params_parts = params_by_part(&model);

    let one = to_tensors(&samples[..1], device)?;
    reset_peak_rss();
    let infer_parts_s = infer_by_part(&model, &model_cfg, &one, iters);
    let mut infer = Vec::with_capacity(iters);
    for i in 0..iters + 1 {
        let t = Instant::now();
        let dets = model.detect(&one, &[], &model_cfg)?;
        std::hint::black_box(dets);
        if i > 0 {
            infer.push(t.elapsed().as_secs_f64());
        }
    }
    let infer_peak_rss = peak_rss();

    reset_peak_rss();
    let batch = to_tensors(&samples[..train_batch], &device.clone().autodiff())?;
    let (train, train_parts_s) = train_steps(&model_cfg, &batch, iters, device)?;
    let train_peak_rss = peak_rss();
    let train_by_part_s = train_by_part(&model_cfg, &batch, iters, device)?;
    Ok(ModelFigures {
        preset: preset.to_string(),
        image,
        dt_feature: sample_cfg.dt_feature,
        params,
        params_parts,
        gflops: report.total().gflops(),
        gflops_parts: [
            report.lidar.gflops(),
            report.radar.gflops(),
            report.backbone.gflops(),
            report.neck.gflops(),
            report.head.gflops(),
        ],
        infer_s: median(infer),
        train_batch,
        train_step_s: median(train),
        infer_parts_s,
        train_parts_s,
        train_by_part_s,
        infer_peak_rss,
        train_peak_rss,
    })
}

/// Median inference time per part over `iters` timed runs (after one warm-up): LiDAR, radar,
/// image backbone, fusion neck, DINO head, post-processing, seconds. The CPU backends run
/// eagerly, so wall time per call is the part's time.
fn infer_by_part(
    model: &Detector,
    model_cfg: &DetectorConfig,
    one: &SampleBatch,
    iters: usize,
) -> [f64; 6] {
    let mut parts: Vec<[f64; 6]> = Vec::with_capacity(iters);
    for i in 0..iters + 1 {
        let mut t = Instant::now();
        let mut lap = || {
            let s = t.elapsed().as_secs_f64();
            t = Instant::now();
            s
        };
        let lidar = model
            .lidar
            .forward(one.lidar_points.clone(), one.lidar_mask.clone());
        let a = lap();
        let radar = model
            .radar
            .forward(one.radar_points.clone(), one.radar_mask.clone());
        let b = lap();
        let image = model.backbone.forward(one.image.clone());
        let c = lap();
        let f = model.neck.forward(stalefusion_fusion::FusionInputs {
            lidar,
            radar,
            camera: stalefusion_fusion::CameraFeatures {
                s8: image.s8,
                s16: image.s16,
                s32: image.s32,
            },
        });
        let d = lap();
        // As `Detector::detect`: the head reads the LiDAR depth where the preset uses it.
        let depth = model
            .head
            .uses_depth_map()
            .then(|| model.lidar_depth_map(one, &ForwardOptions::default()));
        let out = model.head.forward_with_depth(
            vec![f.s8, f.s16, f.s32],
            one.intrinsics.clone(),
            depth.as_ref(),
            None,
            0,
        );
        let e = lap();
        let dets = stalefusion_dino::postprocess(out.last(), &model_cfg.postprocess);
        std::hint::black_box(dets);
        let g = lap();
        if i > 0 {
            parts.push([a, b, c, d, e, g]);
        }
    }
    std::array::from_fn(|k| median(parts.iter().map(|p| p[k]).collect()))
}

/// `iters` timed AdamW training steps on `batch` (after one warm-up) of a fresh model: each
/// step's time and the median forward + losses, backward and optimizer phases, seconds.
fn train_steps(
    model_cfg: &DetectorConfig,
    batch: &SampleBatch,
    iters: usize,
    device: &Device,
) -> Result<(Vec<f64>, [f64; 3]), BenchError> {
    let ad = device.clone().autodiff();
    ad.seed(1);
    let mut train_model = model_cfg.init(&ad);
    let criterion = model_cfg.criterion();
    let dropout = model_cfg.modality_dropout();
    let mut optim = AdamWConfig::new().init();
    let mut train = Vec::with_capacity(iters);
    let mut phases: Vec<[f64; 3]> = Vec::with_capacity(iters);
    for i in 0..iters + 1 {
        let t = Instant::now();
        let losses = train_model.loss(batch, &criterion, &dropout, i as u64)?;
        let _ = losses.total.clone().into_scalar::<f32>();
        let forward = t.elapsed().as_secs_f64();
        let raw = losses.total.backward();
        let backward = t.elapsed().as_secs_f64() - forward;
        let grads = GradientsParams::from_grads(raw, &train_model);
        train_model = optim.step(1e-4, train_model, grads);
        // Wait for the step to finish (the backends may run asynchronously).
        let _ = train_model.clone().valid();
        let total = t.elapsed().as_secs_f64();
        if i > 0 {
            train.push(total);
            phases.push([forward, backward, total - forward - backward]);
        }
    }
    Ok((
        train,
        std::array::from_fn(|k| median(phases.iter().map(|p| p[k]).collect())),
    ))
}

/// Trainable parameters per part, in [`ModelFigures::params_parts`]'s order.
pub fn params_by_part(model: &Detector) -> [usize; 6] {
    use stalefusion_yolox::trainable_params as n;
    let dense = model.dense_fused.as_ref().map_or(0, n) + model.dense_camera.as_ref().map_or(0, n);
    [
        n(&model.lidar),
        n(&model.radar),
        n(&model.backbone),
        n(&model.neck),
        n(&model.head),
        dense,
    ]
}

/// Median forward + backward of each part alone, see [`ModelFigures::train_by_part_s`].
fn train_by_part(
    model_cfg: &DetectorConfig,
    batch: &SampleBatch,
    iters: usize,
    device: &Device,
) -> Result<[f64; 5], BenchError> {
    let ad = device.clone().autodiff();
    ad.seed(1);
    let model = model_cfg.init(&ad);
    let criterion = model_cfg.criterion();
    let targets = image_targets(batch)?;
    let sum = |t: Tensor<4>| t.sum();
    let mut laps: Vec<[f64; 5]> = Vec::with_capacity(iters);
    for i in 0..iters + 1 {
        let time = |f: &mut dyn FnMut() -> Tensor<1>| {
            let t = Instant::now();
            let grads = f().backward();
            std::hint::black_box(grads);
            t.elapsed().as_secs_f64()
        };
        let lidar = time(&mut || {
            sum(model
                .lidar
                .forward(batch.lidar_points.clone(), batch.lidar_mask.clone()))
        });
        let radar = time(&mut || {
            sum(model
                .radar
                .forward(batch.radar_points.clone(), batch.radar_mask.clone()))
        });
        let backbone = time(&mut || {
            let f = model.backbone.forward(batch.image.clone());
            sum(f.s8) + sum(f.s16) + sum(f.s32)
        });
        // The neck and the head on detached inputs, so only their own graph runs backward.
        let image = model.backbone.forward(batch.image.clone());
        let neck_inputs = stalefusion_fusion::FusionInputs {
            lidar: model
                .lidar
                .forward(batch.lidar_points.clone(), batch.lidar_mask.clone())
                .detach(),
            radar: model
                .radar
                .forward(batch.radar_points.clone(), batch.radar_mask.clone())
                .detach(),
            camera: stalefusion_fusion::CameraFeatures {
                s8: image.s8.clone().detach(),
                s16: image.s16.clone().detach(),
                s32: image.s32.clone().detach(),
            },
        };
        let neck = time(&mut || {
            let f = model.neck.forward(neck_inputs.clone());
            sum(f.s8) + sum(f.s16) + sum(f.s32)
        });
        let f = model.neck.forward(neck_inputs);
        let levels = vec![f.s8.detach(), f.s16.detach(), f.s32.detach()];
        let depth = model
            .head
            .uses_depth_map()
            .then(|| model.lidar_depth_map(batch, &ForwardOptions::default()));
        let head = time(&mut || {
            let out = model.head.forward_with_depth(
                levels.clone(),
                batch.intrinsics.clone(),
                depth.as_ref(),
                Some(&targets),
                i as u64,
            );
            criterion.forward(&out, &targets).total
        });
        if i > 0 {
            laps.push([lidar, radar, backbone, neck, head]);
        }
    }
    Ok(std::array::from_fn(|k| {
        median(laps.iter().map(|p| p[k]).collect())
    }))
}

/// Writes `batch` for the PyTorch twin (`scripts/bench/torch_model_twin.py --inputs`) into
/// `dir`: `meta.json` with every tensor's shape, the target counts, the pillar grid and the
/// image size, and one raw little-endian C-order file per tensor (`NAME.f32`, `classes.i64`,
/// `valid.u8`, `ignore.u8`).
pub fn export_batch(dir: &std::path::Path, batch: &SampleBatch) -> Result<(), BenchError> {
    /// One tensor file: name, extension, shape, bytes.
    type File = (&'static str, &'static str, Vec<usize>, Vec<u8>);
    fn floats<const D: usize>(name: &'static str, t: &Tensor<D>) -> Result<File, BenchError> {
        let v = t.clone().into_data().convert::<f32>().try_to_vec::<f32>()?;
        let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        Ok((name, "f32", t.dims().to_vec(), bytes))
    }
    fn flags(name: &'static str, t: &Tensor<2, Bool>) -> Result<File, BenchError> {
        let v = t.clone().int().into_data().convert::<i64>();
        let bytes = v
            .try_to_vec::<i64>()?
            .iter()
            .map(|&x| u8::from(x != 0))
            .collect();
        Ok((name, "u8", t.dims().to_vec(), bytes))
    }
    let classes = batch.classes.clone().into_data().convert::<i64>();
    let classes = classes.try_to_vec::<i64>()?;
    let files = [
        floats("image", &batch.image)?,
        floats("lidar_points", &batch.lidar_points)?,
        floats("lidar_mask", &batch.lidar_mask)?,
        floats("radar_points", &batch.radar_points)?,
        floats("radar_mask", &batch.radar_mask)?,
        (
            "classes",
            "i64",
            batch.classes.dims().to_vec(),
            classes.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ),
        floats("boxes2d", &batch.boxes2d)?,
        floats("boxes3d", &batch.boxes3d)?,
        floats("velocities", &batch.velocities)?,
        flags("valid", &batch.valid)?,
        flags("ignore", &batch.ignore)?,
        floats("intrinsics", &batch.intrinsics)?,
    ];
    std::fs::create_dir_all(dir).map_err(|e| BenchError::io(dir, e))?;
    let mut shapes = serde_json::Map::new();
    for (name, ext, shape, bytes) in files {
        shapes.insert(name.to_string(), serde_json::json!(shape));
        let path = dir.join(format!("{name}.{ext}"));
        std::fs::write(&path, bytes).map_err(|e| BenchError::io(&path, e))?;
    }
    let meta = serde_json::json!({
        "shapes": shapes,
        "num_targets": batch.num_targets,
        "grid": [batch.grid.0, batch.grid.1],
        "image_size": [batch.image_size.0, batch.image_size.1],
    });
    let path = dir.join("meta.json");
    std::fs::write(&path, serde_json::to_string_pretty(&meta)?)
        .map_err(|e| BenchError::io(&path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vm_hwm_is_read_in_bytes() {
        let status =
            "Name:\tstalefusion\nVmPeak:\t  999 kB\nVmHWM:\t   12345 kB\nVmRSS:\t 100 kB\n";
        assert_eq!(parse_vm_hwm(status), Some(12345 * 1024));
        assert_eq!(parse_vm_hwm("VmRSS: 1 kB\n"), None);
    }

    #[test]
    fn the_cpu_is_named_from_cpuinfo() {
        let info = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD  EPYC 7B13\n\
                    processor\t: 1\nmodel name\t: AMD  EPYC 7B13\n";
        assert_eq!(parse_cpu_name(info).as_deref(), Some("AMD EPYC 7B13"));
        assert_eq!(parse_cpu_name("model name\t:\n"), None);
        assert_eq!(parse_cpu_name("processor: 0\n"), None);
    }

    #[test]
    fn peak_rss_grows_with_a_touched_allocation_and_resets() {
        if peak_rss().is_none() {
            return; // not Linux
        }
        reset_peak_rss();
        let before = peak_rss().unwrap_or(0);
        let v = vec![1u8; 64 << 20];
        std::hint::black_box(&v);
        let during = peak_rss().unwrap_or(0);
        assert!(during >= before + (60 << 20), "{before} -> {during}");
        drop(v);
        reset_peak_rss();
        let after = peak_rss().unwrap_or(0);
        assert!(
            after + (32 << 20) < during,
            "{during} -> {after} after reset"
        );
    }
}
