//! Data-parallel steps: the batch split over two devices gives exactly the loss and the
//! gradients of the chunks computed one by one and combined by their share of the objects.

use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::*;
use stalefusion_data::{Dataset, Sample, SampleConfig, to_tensors};
use stalefusion_detector::{InputLayout, ModelConfig};
use stalefusion_run::Stage;
use stalefusion_run::task::{data_parallel_loss, split_even};
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::simulate_segment;

fn samples(n: usize) -> Vec<Sample> {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = SimConfig {
        duration_s: 1.0,
        segments: 1,
        seed: 4,
        ..SimConfig::default()
    };
    cfg.rig.cameras.retain(|c| c.name == "front");
    cfg.rig.radars.truncate(1);
    let path = dir.path().join("s.mcap");
    simulate_segment(&cfg, 0, &path, &|_| {}).expect("simulate");
    let ds = Dataset::open(&[&path], SampleConfig::default()).expect("dataset");
    (0..n)
        .map(|i| ds.sample_at(i + 2, 0, 0).expect("sample"))
        .collect()
}

/// The gradient of every float parameter, flattened, in visiting order.
fn gradients<M: Module>(model: &M, grads: &burn::tensor::Gradients) -> Vec<Vec<f32>> {
    struct G<'a>(&'a burn::tensor::Gradients, Vec<Vec<f32>>);
    impl ModuleVisitor for G<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = param.val().grad(self.0) {
                self.1.push(g.into_data().try_to_vec().expect("f32"));
            }
        }
    }
    let mut g = G(grads, Vec::new());
    model.visit(&mut g);
    g.1
}

#[test]
fn two_devices_give_the_combined_chunk_losses_and_gradients() {
    let samples = samples(3);
    let device = Device::flex().autodiff();
    let layout = InputLayout::from_sample_config(
        &SampleConfig::default(),
        (
            samples[0].image.width as usize,
            samples[0].image.height as usize,
        ),
    );
    let cfg = ModelConfig::preset_or_file("tiny")
        .expect("preset")
        .resolve(&layout)
        .expect("resolve");
    device.seed(2);
    let model = cfg.init(&device);
    let criterion = cfg.criterion();
    let dropout = cfg.modality_dropout();

    // The CPU backend has one device: the same one twice exercises the split and the replica.
    let devices = [device.clone(), device.clone()];
    let dp = data_parallel_loss(
        &model,
        &samples,
        &devices,
        &criterion,
        &dropout,
        9,
        Stage::Detector,
    )
    .expect("data-parallel loss");
    let dp_value: f32 = dp.total.clone().into_scalar();
    let dp_grads = gradients(&model, &dp.total.backward());

    // By hand: each chunk alone, weighted by its share of the non-ignored objects.
    let chunks = split_even(&samples, 2);
    assert_eq!((chunks[0].len(), chunks[1].len()), (2, 1));
    let objects = |c: &[Sample]| {
        c.iter()
            .flat_map(|s| &s.targets)
            .filter(|t| !t.ignore)
            .count()
            .max(1) as f64
    };
    let all = objects(chunks[0]) + objects(chunks[1]);
    let mut total: Option<Tensor<1>> = None;
    for (i, chunk) in chunks.iter().enumerate() {
        let batch = to_tensors(chunk, &device).expect("batch");
        let seed = 9 ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let l = model
            .loss(&batch, &criterion, &dropout, seed)
            .expect("loss");
        let part = l.total.mul_scalar(objects(chunk) / all);
        total = Some(match total {
            Some(t) => t + part,
            None => part,
        });
    }
    let total = total.expect("two chunks");
    let value: f32 = total.clone().into_scalar();
    let grads = gradients(&model, &total.backward());
    assert_eq!(dp_value.to_bits(), value.to_bits(), "{dp_value} vs {value}");
    assert_eq!(dp_grads.len(), grads.len());
    assert!(dp_grads.len() > 100);
    // Summed in another order, an element that cancels to near zero keeps an absolute error of
    // the order of its tensor's other elements: compare each element to its tensor's scale.
    let worst = dp_grads
        .iter()
        .zip(&grads)
        .map(|(a, b)| {
            let scale = a.iter().chain(b).fold(0.0f32, |m, v| m.max(v.abs()));
            let diff = a
                .iter()
                .zip(b)
                .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
            diff / (scale + 1e-12)
        })
        .fold(0.0f32, f32::max);
    eprintln!("largest gradient difference: {worst} of its tensor's scale");
    assert!(
        worst < 1e-4,
        "largest gradient difference {worst} of its tensor's scale"
    );
    // Every named term is the weighted mix of the chunks' terms and is finite.
    assert!(dp.terms.iter().all(|(_, v)| v.is_finite()) && !dp.terms.is_empty());
}
