//! Times one forward, and one forward + backward, of each YOLOX preset on the flex CPU backend.
//!
//! `cargo run -p stalefusion-yolox --example forward_time --release -- [batch] [height] [width]`

use std::time::Instant;

use burn::prelude::*;
use stalefusion_yolox::{YoloxPreset, trainable_params};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("batch, height and width are integers"))
        .collect();
    let (b, h, w) = match args[..] {
        [b, h, w] => (b, h, w),
        [] => (2, 64, 128),
        _ => panic!("usage: forward_time [batch height width]"),
    };
    for preset in YoloxPreset::ALL {
        let config = preset.config();
        let device = Device::flex();
        let model = config.init(&device);
        let image = Tensor::<4>::ones([b, 3, h, w], &device);
        let _ = model.forward(image.clone()).s32.into_data(); // warm-up
        let start = Instant::now();
        let _ = model.forward(image).s32.into_data();
        let forward = start.elapsed();

        let train = device.autodiff();
        let model = config.init(&train);
        let image = Tensor::<4>::ones([b, 3, h, w], &train);
        let start = Instant::now();
        let out = model.forward(image);
        let loss = out.s8.powi_scalar(2).mean()
            + out.s16.powi_scalar(2).mean()
            + out.s32.powi_scalar(2).mean();
        let _grads = loss.backward();
        let step = start.elapsed();
        println!(
            "{preset:?}: {} params, [{b}, 3, {h}, {w}] forward {forward:.2?}, forward+backward {step:.2?}",
            trainable_params(&model)
        );
    }
}
