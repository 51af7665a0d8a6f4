//! Box utilities and losses against numpy reference values
//! (`scripts/fixtures/dino_fixtures.py`, committed in `tests/fixtures/dino_losses.json`) and
//! hand-derived cases.

use burn::tensor::{Device, Tensor, TensorData};
use serde::Deserialize;
use stalefusion_dino::boxes::{
    box_cxcywh_to_xyxy, box_xyxy_to_cxcywh, cxcywh_to_xyxy, generalized_box_iou, giou,
};
use stalefusion_dino::loss::{focal_term, giou_loss, l1_loss, sigmoid_focal_loss};

#[derive(Deserialize)]
struct Fixture {
    boxes_a_cxcywh: Vec<Vec<f32>>,
    boxes_b_cxcywh: Vec<Vec<f32>>,
    boxes_a_xyxy: Vec<Vec<f32>>,
    boxes_b_xyxy: Vec<Vec<f32>>,
    giou_ab: Vec<Vec<f32>>,
    logits: Vec<Vec<f32>>,
    targets: Vec<Vec<f32>>,
    num_boxes: f32,
    alpha: f32,
    gamma: f32,
    focal_loss: f32,
    matched: usize,
    l1_loss: f32,
    giou_loss: f32,
}

fn fixture() -> Fixture {
    serde_json::from_str(include_str!("fixtures/dino_losses.json")).expect("fixture parses")
}

fn tensor(rows: &[Vec<f32>], device: &Device) -> Tensor<2> {
    let (n, k) = (rows.len(), rows[0].len());
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    Tensor::from_data(TensorData::new(flat, [n, k]), device)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn assert_all_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol, "{what}[{i}]: {g} vs {w}");
    }
}

#[test]
fn box_conversions_match_reference() {
    let f = fixture();
    let device = Device::flex();
    let a = tensor(&f.boxes_a_cxcywh, &device);
    let want: Vec<f32> = f.boxes_a_xyxy.iter().flatten().copied().collect();
    assert_all_close("xyxy", &values(box_cxcywh_to_xyxy(a.clone())), &want, 1e-6);
    let back = values(box_xyxy_to_cxcywh(box_cxcywh_to_xyxy(a.clone())));
    assert_all_close("round trip", &back, &values(a), 1e-6);
    for (b, want) in f.boxes_a_cxcywh.iter().zip(&f.boxes_a_xyxy) {
        let got = cxcywh_to_xyxy([b[0], b[1], b[2], b[3]]);
        assert_all_close("xyxy (host)", &got, want, 1e-6);
    }
}

#[test]
fn pairwise_giou_matches_reference() {
    let f = fixture();
    let device = Device::flex();
    let a = tensor(&f.boxes_a_xyxy, &device);
    let b = tensor(&f.boxes_b_xyxy, &device);
    let got = generalized_box_iou(a, b);
    assert_eq!(got.dims(), [f.boxes_a_xyxy.len(), f.boxes_b_xyxy.len()]);
    let want: Vec<f32> = f.giou_ab.iter().flatten().copied().collect();
    assert_all_close("giou", &values(got), &want, 1e-5);
    // The host version agrees too, and the fixture has its GIoU = 1 duplicate.
    for (i, a) in f.boxes_a_xyxy.iter().enumerate() {
        for (j, b) in f.boxes_b_xyxy.iter().enumerate() {
            let g = giou([a[0], a[1], a[2], a[3]], [b[0], b[1], b[2], b[3]]);
            assert!((g - f.giou_ab[i][j]).abs() <= 1e-5, "host giou[{i}][{j}]");
        }
    }
    assert!((f.giou_ab[2][0] - 1.0).abs() < 1e-6);
}

#[test]
fn focal_loss_matches_reference() {
    let f = fixture();
    let device = Device::flex();
    let loss = sigmoid_focal_loss(
        tensor(&f.logits, &device),
        tensor(&f.targets, &device),
        f.num_boxes,
        f.alpha,
        f.gamma,
    );
    let got = values(loss)[0];
    assert!(
        (got - f.focal_loss).abs() <= 1e-5 * f.focal_loss.abs().max(1.0),
        "{got} vs {}",
        f.focal_loss
    );
}

/// Hand-derived: at logit 0, p = 1/2 and CE = ln 2, so a positive costs α·(1/2)²·ln 2 and a
/// negative (1 − α)·(1/2)²·ln 2; γ = 0, α = 1/2 gives half the binary cross entropy.
#[test]
fn focal_loss_hand_derived() {
    let ln2 = std::f32::consts::LN_2;
    assert!((focal_term(0.0, 1.0, 0.25, 2.0) - 0.25 * 0.25 * ln2).abs() < 1e-7);
    assert!((focal_term(0.0, 0.0, 0.25, 2.0) - 0.75 * 0.25 * ln2).abs() < 1e-7);
    let x = 1.3f32;
    let bce = (1.0 + (-x).exp()).ln();
    assert!((focal_term(x, 1.0, 0.5, 0.0) - 0.5 * bce).abs() < 1e-6);
    // Large logits stay finite (stable log-sigmoid).
    assert!(focal_term(80.0, 0.0, 0.25, 2.0).is_finite());
    assert!(focal_term(-80.0, 1.0, 0.25, 2.0).is_finite());
    let device = Device::flex();
    let t = |v: f32| Tensor::<2>::from_data(TensorData::new(vec![v], [1, 1]), &device);
    let loss = values(sigmoid_focal_loss(t(0.0), t(1.0), 2.0, 0.25, 2.0))[0];
    assert!((loss - 0.25 * 0.25 * ln2 / 2.0).abs() < 1e-7);
}

#[test]
fn box_losses_match_reference() {
    let f = fixture();
    let device = Device::flex();
    let n = f.matched;
    let a = tensor(&f.boxes_a_cxcywh[..n], &device);
    let b = tensor(&f.boxes_b_cxcywh[..n], &device);
    let l1 = values(l1_loss(a.clone(), b.clone(), f.num_boxes))[0];
    assert!((l1 - f.l1_loss).abs() <= 1e-5, "{l1} vs {}", f.l1_loss);
    let g = values(giou_loss(a, b, f.num_boxes))[0];
    assert!((g - f.giou_loss).abs() <= 1e-5, "{g} vs {}", f.giou_loss);
}

/// The losses differentiate: the gradient of the GIoU loss moves a box towards its target.
#[test]
fn giou_loss_has_gradients() {
    let device = Device::flex().autodiff();
    let pred = Tensor::<2>::from_data(
        TensorData::new(vec![0.4f32, 0.5, 0.2, 0.2], [1, 4]),
        &device,
    )
    .require_grad();
    let target = Tensor::<2>::from_data(
        TensorData::new(vec![0.5f32, 0.5, 0.2, 0.2], [1, 4]),
        &device,
    );
    let grads = giou_loss(pred.clone(), target, 1.0).backward();
    let g = values(pred.grad(&grads).unwrap());
    assert!(g[0] < 0.0, "descending the loss moves cx right: {g:?}");
}
