//! The assembled detector: every preset builds and runs, every parameter learns, a dropped
//! camera contributes nothing, weights round-trip and refuse the wrong preset, and the FLOP
//! count mirrors the model's layers.

mod common;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use stalefusion_data::{SampleBatch, SampleConfig, to_tensors};
use stalefusion_detector::dense::DenseAuxConfig;
use stalefusion_detector::{
    DetectorConfig, DetectorError, ForwardOptions, InputLayout, ModelConfig, PRESETS, flops,
    image_targets, io,
};
use stalefusion_dino::{Center3d, CriterionConfig, DinoHeadConfig, PostprocessConfig};
use stalefusion_fusion::{Modality, ModalityDropoutConfig};
use stalefusion_testkit::{params_without_gradient, uniform};

fn layout() -> InputLayout {
    InputLayout::from_sample_config(
        &SampleConfig::default(),
        (common::WIDTH as usize, common::HEIGHT as usize),
    )
}

fn resolved(preset: &str) -> DetectorConfig {
    ModelConfig::preset_or_file(preset)
        .expect("preset")
        .resolve(&layout())
        .expect("resolve")
}

/// A batch of two simulated samples (one segment, shared by the tests of this file).
fn simulated_batch(device: &Device) -> SampleBatch {
    use std::sync::OnceLock;
    static SAMPLES: OnceLock<(tempfile::TempDir, Vec<stalefusion_data::Sample>)> = OnceLock::new();
    let (_, samples) = SAMPLES.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let ds = common::dataset(dir.path(), 5);
        let samples = common::busiest_samples(&ds, 2);
        (dir, samples)
    });
    to_tensors(samples, device).expect("batch")
}

#[test]
fn every_preset_runs_and_has_the_documented_shapes() {
    let device = Device::flex();
    let batch = simulated_batch(&device);
    for (name, _) in PRESETS {
        let cfg = resolved(name);
        let model = cfg.init(&device);
        let out = model
            .forward(&batch, &ForwardOptions::default())
            .expect("forward");
        let tokens: usize = flops::level_sizes(&cfg).iter().map(|(h, w)| h * w).sum();
        let q = cfg.head.num_queries.min(tokens);
        assert_eq!(out.layers.len(), cfg.head.dec_layers, "{name}");
        for layer in &out.layers {
            assert_eq!(layer.logits.dims(), [2, q, 3], "{name}");
            assert_eq!(layer.boxes.dims(), [2, q, 4], "{name}");
            let b3 = layer.boxes3d.as_ref().expect("3D head");
            assert_eq!(b3.dims(), [2, q, stalefusion_dino::BOX3_ENCODED], "{name}");
        }
        assert_eq!(out.encoder.logits.dims(), [2, q, 3], "{name}");
        assert!(out.dn.is_none(), "no denoising without targets");
        let boxes: Vec<f32> = out
            .last()
            .boxes
            .clone()
            .into_data()
            .try_to_vec()
            .expect("f32");
        assert!(boxes.iter().all(|v| (0.0..=1.0).contains(v)), "{name}");
    }
}

#[test]
fn every_parameter_gets_a_gradient_in_one_training_step() {
    let device = Device::flex().autodiff();
    let batch = simulated_batch(&device);
    let cfg = resolved("tiny");
    let mut model = cfg.init(&device);
    // Probability 0: a dropped modality would (rightly) leave its encoder without gradient.
    let dropout = stalefusion_fusion::ModalityDropoutConfig::new()
        .with_prob(0.0)
        .init();
    let criterion = cfg.criterion();
    // Deformable DETR and DINO zero-initialize the last layers of the sampling offsets,
    // attention weights and box MLPs, which blocks the gradient of what lies before them
    // until the first update; so one step first, then every parameter must learn.
    let losses = model.loss(&batch, &criterion, &dropout, 3).expect("loss");
    let grads = GradientsParams::from_grads(losses.total.backward(), &model);
    model = AdamWConfig::new().init().step(1e-3, model, grads);
    let losses = model.loss(&batch, &criterion, &dropout, 4).expect("loss");
    let grads = losses.total.backward();
    let (seen, bad) = params_without_gradient(&model, &grads);
    assert!(seen > 100, "visited {seen} parameters");
    assert!(bad.is_empty(), "no gradient: {bad:?}");
}

#[test]
fn a_dropped_modality_contributes_exactly_zero() {
    let device = Device::flex();
    let batch = simulated_batch(&device);
    let cfg = resolved("tiny");
    let model = cfg.init(&device);
    let mut other = batch.clone();
    other.image = uniform(batch.image.dims(), -2.0, 2.0, 9, &device);
    let run = |b: &SampleBatch, drop: &[Modality]| -> Vec<f32> {
        let opts = ForwardOptions {
            drop,
            ..Default::default()
        };
        let out = model.forward(b, &opts).expect("forward");
        let mut v: Vec<f32> = out
            .last()
            .logits
            .clone()
            .into_data()
            .try_to_vec()
            .expect("f32");
        v.extend(
            out.last()
                .boxes
                .clone()
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32"),
        );
        v
    };
    assert_eq!(
        run(&batch, &[Modality::Camera]),
        run(&other, &[Modality::Camera])
    );
    assert_ne!(run(&batch, &[]), run(&other, &[]), "the camera matters");
    // The model still runs with LiDAR or radar dropped.
    for m in [Modality::Lidar, Modality::Radar] {
        assert!(run(&batch, &[m]).iter().all(|v| v.is_finite()));
    }
    // With both dropped (the camera-only set) the points no longer matter, the image does.
    let camera_only = [Modality::Lidar, Modality::Radar];
    let mut moved = batch.clone();
    moved.lidar_points = uniform(batch.lidar_points.dims(), -2.0, 2.0, 10, &device);
    moved.radar_points = uniform(batch.radar_points.dims(), -2.0, 2.0, 11, &device);
    assert_eq!(run(&batch, &camera_only), run(&moved, &camera_only));
    assert_ne!(run(&batch, &camera_only), run(&other, &camera_only));
}

#[test]
fn the_lidar_depth_map_holds_each_cells_nearest_point() {
    let device = Device::flex();
    let batch = simulated_batch(&device);
    let model = resolved("tiny").init(&device);
    let [b, p, n, d] = batch.lidar_points.dims();
    let points: Vec<f32> = batch
        .lidar_points
        .clone()
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32");
    let mask: Vec<f32> = batch
        .lidar_mask
        .clone()
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32");
    // Host reference: the nearest real point per cell.
    let mut cell = vec![f32::INFINITY; b * p];
    for (i, nearest) in cell.iter_mut().enumerate() {
        for k in 0..n {
            let z = points[(i * n + k) * d + 2];
            if mask[i * n + k] > 0.5 && z > 0.0 {
                *nearest = nearest.min(z);
            }
        }
    }
    let prior = 40.0f32;
    let want: Vec<f32> = cell
        .iter()
        .map(|&z| if z.is_finite() { z } else { prior })
        .collect();
    assert!(
        want.iter().any(|&z| z != prior),
        "the sample has LiDAR points"
    );
    let depths = |opts: &ForwardOptions| -> Vec<f32> {
        let map = model.lidar_depth_map(&batch, opts);
        map.ln_depth()
            .exp()
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32")
    };
    let got = depths(&ForwardOptions::default());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!((g - w).abs() <= 1e-4 * w, "cell {i}: {g} vs {w}");
    }
    // A dropped LiDAR (for every sample, or for one by the training dropout) leaves the prior.
    let dropped = depths(&ForwardOptions {
        drop: &[Modality::Lidar],
        ..Default::default()
    });
    assert!(dropped.iter().all(|&z| (z - prior).abs() < 1e-3));
    let choices = [Some(Modality::Lidar), Some(Modality::Camera)];
    let one = depths(&ForwardOptions {
        dropout: Some(&choices),
        ..Default::default()
    });
    assert!(one[..p].iter().all(|&z| (z - prior).abs() < 1e-3));
    assert_eq!(one[p..], got[p..]);
}

/// With `depth_fine_cells` the map also holds every half and quarter cell's nearest point,
/// against a host reference that places each point by its pixel offset in its cell.
#[test]
fn the_fine_depth_levels_hold_each_sub_cells_nearest_point() {
    let device = Device::flex();
    let batch = simulated_batch(&device);
    let mut cfg = resolved("tiny");
    cfg.head.depth_fine_cells = true;
    let model = cfg.init(&device);
    let [b, p, n, d] = batch.lidar_points.dims();
    let (gh, gw) = batch.grid;
    let stride = (batch.image_size.0 / gw) as f32;
    let vec = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().expect("f32");
    let points = vec(batch.lidar_points.clone());
    let mask: Vec<f32> = batch
        .lidar_mask
        .clone()
        .into_data()
        .try_to_vec()
        .expect("f32");
    let map = model.lidar_depth_map(&batch, &ForwardOptions::default());
    for (level, f) in [(1usize, 2usize), (2, 4)] {
        let mut want = vec![f32::INFINITY; b * gh * f * gw * f];
        for i in 0..b * p {
            let (s, cell) = (i / p, i % p);
            let (row, col) = (cell / gw, cell % gw);
            for k in 0..n {
                let pt = &points[(i * n + k) * d..(i * n + k + 1) * d];
                if mask[i * n + k] <= 0.5 || pt[2] <= 0.0 {
                    continue;
                }
                let part = |offset: f32| {
                    (((offset + stride / 2.0) / (stride / f as f32)).floor() as usize).min(f - 1)
                };
                let (r, c) = (row * f + part(pt[d - 1]), col * f + part(pt[d - 2]));
                let slot = &mut want[s * gh * f * gw * f + r * gw * f + c];
                *slot = slot.min(pt[2]);
            }
        }
        let got: Vec<f32> = map
            .level(level)
            .expect("fine level")
            .clone()
            .into_data()
            .try_to_vec()
            .expect("f32");
        let filled = want.iter().filter(|z| z.is_finite()).count();
        assert!(filled > 10, "level {level}: the sample has points");
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            let w = if w.is_finite() { *w } else { 0.0 };
            assert!(
                (g - w).abs() <= 1e-4 * w.max(1.0),
                "level {level} cell {i}: {g} vs {w}"
            );
        }
    }
    // The level-0 map is the one without the fine levels.
    let coarse = resolved("tiny")
        .init(&device)
        .lidar_depth_map(&batch, &ForwardOptions::default());
    assert!(coarse.level(1).is_none());
    let plain: Vec<f32> = coarse.ln_depth().into_data().try_to_vec().expect("f32");
    let with_fine: Vec<f32> = map.ln_depth().into_data().try_to_vec().expect("f32");
    assert_eq!(plain, with_fine);
}

#[test]
fn save_and_load_round_trip_bit_exactly_and_refuse_another_preset() {
    let device = Device::flex();
    let batch = simulated_batch(&device);
    let cfg = resolved("tiny");
    let model = cfg.init(&device);
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model");
    io::save(&model, &cfg, &path).expect("save");
    let (loaded, loaded_cfg) = io::load(&path, Some(&cfg), &device).expect("load");
    assert_eq!(loaded_cfg.preset, "tiny");
    // Every tensor (parameters and batch-norm statistics) bit for bit; the bytes themselves
    // also hold the parameters' ids, which a loaded model keeps as its own.
    let (a, b) = (tensor_bits(&loaded), tensor_bits(&model));
    assert_eq!(a.len(), b.len());
    assert!(a == b, "loaded tensors differ from the saved ones");
    let logits = |m: &stalefusion_detector::Detector| -> Vec<f32> {
        m.forward(&batch, &ForwardOptions::default())
            .expect("forward")
            .last()
            .logits
            .clone()
            .into_data()
            .try_to_vec()
            .expect("f32")
    };
    assert_eq!(logits(&loaded), logits(&model));
    assert_eq!(loaded_cfg.head.center3d, Center3d::Reference);

    // A config saved before the anchored 3D centre existed loads as the head it was.
    let json = serde_json::to_string(&cfg).expect("json");
    let mut old: serde_json::Value = serde_json::from_str(&json).expect("value");
    let head = old["head"].as_object_mut().expect("head");
    head.remove("center3d");
    head.remove("depth_prior_m");
    head.remove("depth_from_points");
    let legacy = io::parse_config(&old.to_string()).expect("legacy config");
    assert_eq!(legacy.head.center3d, Center3d::Absolute);
    assert!(!legacy.head.depth_from_points);
    assert!(loaded_cfg.head.depth_from_points);
    assert_eq!(
        io::parse_config(&json).expect("config").head.center3d,
        Center3d::Reference
    );

    let small = resolved("small");
    match io::load(&path, Some(&small), &device) {
        Err(DetectorError::WrongModel {
            found, expected, ..
        }) => assert_eq!((found.as_str(), expected.as_str()), ("tiny", "small")),
        other => panic!("expected WrongModel, got {:?}", other.map(|_| ())),
    }
    let err = io::load(&path, Some(&small), &device).expect_err("error");
    let message = err.to_string();
    assert!(
        message.contains("tiny") && message.contains("small") && message.contains("model"),
        "{message}"
    );
    // Weights of another shape under a matching config file are refused, not half-loaded.
    let other = small.init(&device);
    std::fs::write(
        path.join(io::WEIGHTS_FILE),
        io::to_bytes(&other).expect("bytes"),
    )
    .expect("write");
    assert!(io::load(&path, None, &device).is_err());
}

#[test]
fn init_from_takes_every_tensor_of_the_same_name_or_refuses_them_all() {
    let device = Device::flex();
    let dir = tempfile::tempdir().expect("tempdir");
    // The source: a tiny model without dense heads (as a pre-training of the parts).
    let mut without = resolved("tiny");
    without.dense = without.dense.with_fused_weight(0.0).with_camera_weight(0.0);
    let source = without.init(&device);
    let src_dir = dir.path().join("source");
    io::save(&source, &without, &src_dir).expect("save");
    // Into a tiny model with the heads: the shared tensors are the source's, the heads keep
    // their initialization.
    let cfg = resolved("tiny");
    let fresh = cfg.init(&device);
    let (model, report) = io::init_from(fresh.clone(), &src_dir, &[]).expect("init_from");
    assert_eq!(report.loaded, tensor_bits(&source).len());
    assert!(!report.kept.is_empty() && report.kept.iter().all(|k| k.starts_with("dense")));
    assert!(report.unused.is_empty(), "{:?}", report.unused);
    let (a, b) = (tensor_bits(&model.lidar), tensor_bits(&source.lidar));
    assert!(a == b, "the LiDAR encoder is the source's");
    let (a, b) = (
        tensor_bits(&model.dense_camera),
        tensor_bits(&fresh.dense_camera),
    );
    assert!(a == b, "the camera head kept its initialization");
    // Another preset: same names, other shapes; the error lists them and nothing loads.
    let small = resolved("small").init(&device);
    // Only the named parts: the LiDAR encoder's tensors and nothing else.
    let (part, report) =
        io::init_from(fresh.clone(), &src_dir, &["lidar".to_string()]).expect("init_only");
    assert_eq!(report.loaded, tensor_bits(&source.lidar).len());
    assert!(tensor_bits(&part.lidar) == tensor_bits(&source.lidar));
    assert!(tensor_bits(&part.radar) == tensor_bits(&fresh.radar));
    let err = io::init_from(small, &src_dir, &[]).expect_err("shapes differ");
    let message = err.to_string();
    assert!(
        message.contains("do not fit") && message.contains("nothing loaded"),
        "{message}"
    );
    assert!(
        message.lines().count() > 3,
        "every mismatch listed: {message}"
    );
}

/// A model TOML with only the required keys: every other value is a Burn config's default,
/// so a default lives in one place.
#[test]
fn a_minimal_model_config_takes_the_burn_configs_defaults() {
    let text = r#"
preset = "mine"
[pillars]
lidar_widths = [8]
radar_widths = [8]
[fusion]
fused_channels = 16
[head]
d_model = 32
num_heads = 4
num_points = 2
num_levels = 4
enc_layers = 1
dec_layers = 2
ffn_dim = 64
num_queries = 10
"#;
    let cfg: ModelConfig =
        stalefusion_config::from_str(text, std::path::Path::new("mine.toml")).expect("parse");
    let got = cfg.resolve(&layout()).expect("resolve");
    let debug = |c: &dyn std::fmt::Debug| format!("{c:?}");
    assert_eq!(debug(&got.criterion), debug(&CriterionConfig::new()));
    assert_eq!(got.postprocess, PostprocessConfig::new());
    assert_eq!(got.dropout.prob, ModalityDropoutConfig::new().prob);
    let head = DinoHeadConfig::new(32);
    assert_eq!(
        (got.head.dn_number, got.head.norm_groups, got.head.center3d),
        (head.dn_number, head.norm_groups, head.center3d)
    );
    assert_eq!(
        (
            got.head.label_noise_ratio,
            got.head.box_noise_scale,
            got.head.depth_prior_m,
            got.head.depth_from_points
        ),
        (
            head.label_noise_ratio,
            head.box_noise_scale,
            head.depth_prior_m,
            head.depth_from_points
        )
    );
    let dense = DenseAuxConfig::new();
    assert_eq!(
        (
            got.dense.fused_weight,
            got.dense.camera_weight,
            got.dense.hidden
        ),
        (dense.fused_weight, dense.camera_weight, dense.hidden)
    );
}

/// What a checkpoint saves (`model.json`) reads back as the same resolved config, for
/// every preset.
#[test]
fn every_preset_round_trips_through_the_saved_config() {
    for (name, _) in PRESETS {
        let cfg = resolved(name);
        let text = serde_json::to_string(&cfg).expect("serialize");
        let back = io::parse_config(&text).expect("parse");
        assert_eq!(format!("{back:?}"), format!("{cfg:?}"), "{name}");
    }
}

#[test]
fn a_wrong_key_in_a_model_config_names_the_key_and_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("mine.toml");
    let text = PRESETS[0].1.replace("num_heads = 4", "num_head = 4");
    std::fs::write(&path, text).expect("write");
    let err = ModelConfig::preset_or_file(path.to_str().expect("utf-8"))
        .expect_err("error")
        .to_string();
    assert!(
        err.contains("num_head") && err.contains("mine.toml"),
        "{err}"
    );
    let unknown = ModelConfig::preset_or_file("huge").expect_err("error");
    assert!(unknown.to_string().contains("tiny"), "{unknown}");
}

#[test]
fn batch_targets_come_back_per_image() {
    let device = Device::flex();
    let batch = simulated_batch(&device);
    let targets = image_targets(&batch).expect("targets");
    assert_eq!(targets.len(), 2);
    for (t, &n) in targets.iter().zip(&batch.num_targets) {
        assert_eq!(t.len(), n);
        for b in &t.boxes3d {
            // sin² + cos² = 1 and the object is in front of the camera.
            assert!((b[6] * b[6] + b[7] * b[7] - 1.0).abs() < 1e-4);
            assert!(b[2] > 0.0);
        }
    }
}

/// The bits of every float tensor of `module`, in visiting order.
fn tensor_bits<M: Module>(module: &M) -> Vec<Vec<u32>> {
    struct Bits(Vec<Vec<u32>>);
    impl ModuleVisitor for Bits {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let v: Vec<f32> = param.val().into_data().try_to_vec().expect("f32");
            self.0.push(v.iter().map(|x| x.to_bits()).collect());
        }
    }
    let mut bits = Bits(Vec::new());
    module.visit(&mut bits);
    bits.0
}

/// Sums the elements of the parameters of a rank.
fn weights_of_rank<M: Module>(module: &M, rank: usize) -> f64 {
    struct Sum(f64, usize);
    impl ModuleVisitor for Sum {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if D == self.1 {
                self.0 += param.val().shape().num_elements() as f64;
            }
        }
    }
    let mut sum = Sum(0.0, rank);
    module.visit(&mut sum);
    sum.0
}

#[test]
fn the_flop_count_mirrors_the_layers_of_every_preset() {
    let device = Device::flex();
    for (name, _) in PRESETS {
        let cfg = resolved(name);
        let model = cfg.init(&device);
        let report = flops::count(&cfg);
        assert_eq!(
            report.backbone.weights,
            weights_of_rank(&model.backbone, 4),
            "{name}: backbone convolution kernels"
        );
        assert_eq!(
            report.neck.weights,
            weights_of_rank(&model.neck, 4),
            "{name}: neck convolution kernels"
        );
        assert_eq!(
            report.lidar.weights,
            weights_of_rank(&model.lidar, 2),
            "{name}: LiDAR PFN"
        );
        assert!(report.total().gflops() > 0.0);
    }
    // A hand count: the first PFN layer of the tiny LiDAR encoder is a D_L x 16 matrix
    // applied once per pillar slot.
    let cfg = resolved("tiny");
    let (h, w) = layout().grid();
    let d = layout().lidar_features;
    assert_eq!(flops::count(&cfg).lidar.macs, (d * 16 * h * w) as f64);
}
