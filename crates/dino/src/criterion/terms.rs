//! What a criterion returns: named loss terms by source and kind, their weighted total,
//! and their host values for logging.

use std::fmt;

use burn::tensor::Tensor;

use crate::host;

/// Which predictions a loss term comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LossSource {
    /// The last decoder layer.
    Final,
    /// Decoder layer `i` (of all but the last).
    Aux(usize),
    /// The encoder's top-K proposals.
    Encoder,
    /// The denoising queries of the last decoder layer.
    Denoising,
    /// The denoising queries of decoder layer `i` (of all but the last).
    DenoisingAux(usize),
    /// A dense one-to-many auxiliary head on the fused stride-8 map (training only).
    DenseFused,
    /// A dense one-to-many auxiliary head on the camera's own stride-8 features.
    DenseCamera,
}

impl fmt::Display for LossSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LossSource::Final => f.write_str("final"),
            LossSource::Aux(i) => write!(f, "aux{i}"),
            LossSource::Encoder => f.write_str("enc"),
            LossSource::Denoising => f.write_str("dn"),
            LossSource::DenoisingAux(i) => write!(f, "dn_aux{i}"),
            LossSource::DenseFused => f.write_str("dense"),
            LossSource::DenseCamera => f.write_str("dense_cam"),
        }
    }
}

/// What a loss term measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LossKind {
    /// Sigmoid focal class loss.
    Class,
    /// L1 of the 2D boxes.
    Bbox,
    /// `1 − GIoU` of the 2D boxes.
    Giou,
    /// L1 of the encoded 3D boxes.
    Box3d,
}

impl fmt::Display for LossKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LossKind::Class => "class",
            LossKind::Bbox => "bbox",
            LossKind::Giou => "giou",
            LossKind::Box3d => "3d",
        })
    }
}

/// One unweighted loss term, `[1]`.
#[derive(Debug, Clone)]
pub struct LossTerm {
    /// The predictions it scores.
    pub source: LossSource,
    /// What it measures.
    pub kind: LossKind,
    /// Its (normalized, unweighted) value.
    pub value: Tensor<1>,
}

impl LossTerm {
    /// The name used in logs, `source/kind` (e.g. `final/class`, `aux0/giou`, `dn/3d`).
    pub fn name(&self) -> String {
        format!("{}/{}", self.source, self.kind)
    }
}

/// The criterion's result: the weighted total to minimize and the terms it sums.
#[derive(Debug, Clone)]
pub struct Losses {
    /// `Σ weight(kind) · term`, `[1]`.
    pub total: Tensor<1>,
    /// Every unweighted term, in the order final, aux, enc, dn, dn aux.
    pub terms: Vec<LossTerm>,
    /// The normalizer `num_boxes`: non-ignored objects in the batch, at least 1.
    pub num_boxes: f32,
}

/// Host values of [`Losses`], for logging.
#[derive(Debug, Clone, PartialEq)]
pub struct LossValues {
    /// The weighted total.
    pub total: f32,
    /// `(name, value)` of each unweighted term, see [`LossTerm::name`].
    pub terms: Vec<(String, f32)>,
}

impl LossValues {
    /// The value of the term called `name`.
    pub fn get(&self, name: &str) -> Option<f32> {
        self.terms.iter().find(|(n, _)| n == name).map(|(_, v)| *v)
    }
}

impl Losses {
    /// The term of `source` and `kind`, if computed.
    pub fn get(&self, source: LossSource, kind: LossKind) -> Option<&Tensor<1>> {
        self.terms
            .iter()
            .find(|t| t.source == source && t.kind == kind)
            .map(|t| &t.value)
    }

    /// All values on the host (one read-back).
    pub fn values(&self) -> LossValues {
        let mut all = vec![self.total.clone().detach()];
        all.extend(self.terms.iter().map(|t| t.value.clone().detach()));
        let v = host(Tensor::cat(all, 0));
        LossValues {
            total: v[0],
            terms: self
                .terms
                .iter()
                .map(|t| t.name())
                .zip(v[1..].iter().copied())
                .collect(),
        }
    }
}
