//! AdamW with parameter groups and global-norm gradient clipping.
//!
//! The task splits each step's gradients into named [`GradGroup`]s (e.g. `backbone` at
//! [`OptimConfig::backbone_lr_factor`] and `rest` at 1); [`GroupOptimizers`] keeps one Burn
//! AdamW ([`ModuleOptimizer`]) per group name and steps group `g` with `lr(s) · factor_g`.
//!
//! Gradient clipping is **global**: the L2 norm over every gradient of every group is computed
//! and, when above `grad_clip_norm`, all gradients are scaled by `max / (norm + 1e-6)` (PyTorch's
//! `clip_grad_norm_`, which DINO uses with 0.1). Burn's own `GradientClippingConfig::Norm` clips
//! each parameter tensor separately, so it is not used.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Gradients, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

use crate::schedule::LrScheduleConfig;

/// Optimizer settings (DINO's defaults where it has them).
///
/// ```toml
/// weight_decay = 1e-4
/// betas = [0.9, 0.999]
/// eps = 1e-8
/// grad_clip_norm = 0.1
/// backbone_lr_factor = 1.0
/// [schedule]
/// lr = 1e-4
/// kind = { type = "step", milestones = [11000] }
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// Decoupled (AdamW) weight decay.
    #[serde(default = "default_weight_decay")]
    pub weight_decay: f64,
    /// Adam's `(β1, β2)`.
    #[serde(default = "default_betas")]
    pub betas: [f64; 2],
    /// Adam's ε (PyTorch's default; Burn's default is 1e-5).
    #[serde(default = "default_eps")]
    pub eps: f64,
    /// Maximum global L2 norm of the gradients; absent: no clipping (DINO: 0.1).
    #[serde(default)]
    pub grad_clip_norm: Option<f64>,
    /// Learning-rate factor of the backbone group; the task applies it when it names its
    /// groups. 1 for a backbone trained from scratch, as ours is by default; DINO's 0.1 is
    /// for an ImageNet-pretrained backbone and slows a random one tenfold.
    #[serde(default = "default_backbone_lr_factor")]
    pub backbone_lr_factor: f64,
    /// The learning-rate schedule.
    #[serde(default)]
    pub schedule: LrScheduleConfig,
}

fn default_weight_decay() -> f64 {
    1e-4
}
fn default_betas() -> [f64; 2] {
    [0.9, 0.999]
}
fn default_eps() -> f64 {
    1e-8
}
fn default_backbone_lr_factor() -> f64 {
    1.0
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            weight_decay: default_weight_decay(),
            betas: default_betas(),
            eps: default_eps(),
            grad_clip_norm: None,
            backbone_lr_factor: default_backbone_lr_factor(),
            schedule: LrScheduleConfig::default(),
        }
    }
}

impl OptimConfig {
    /// Checks the values; the message names the offending key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(format!(
                "weight_decay must be finite and >= 0, got {}",
                self.weight_decay
            ));
        }
        if self.betas.iter().any(|b| !(0.0..1.0).contains(b)) {
            return Err(format!("betas must be in [0, 1), got {:?}", self.betas));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(format!("eps must be finite and > 0, got {}", self.eps));
        }
        if let Some(max) = self.grad_clip_norm
            && !(max.is_finite() && max > 0.0)
        {
            return Err(format!("grad_clip_norm must be finite and > 0, got {max}"));
        }
        if !(self.backbone_lr_factor.is_finite() && self.backbone_lr_factor >= 0.0) {
            return Err(format!(
                "backbone_lr_factor must be finite and >= 0, got {}",
                self.backbone_lr_factor
            ));
        }
        self.schedule
            .validate()
            .map_err(|message| format!("schedule.{message}"))
    }

    /// The Burn AdamW of one group (without Burn's per-tensor clipping; see the module doc).
    pub fn adamw(&self) -> ModuleOptimizer {
        AdamWConfig::new()
            .with_beta_1(self.betas[0] as f32)
            .with_beta_2(self.betas[1] as f32)
            .with_epsilon(self.eps as f32)
            .with_weight_decay(self.weight_decay as f32)
            .init()
    }
}

/// The gradients of one parameter group, stepped at `lr(s) · lr_factor`.
#[derive(Debug)]
pub struct GradGroup {
    /// Group name: `[A-Za-z0-9_-]+` (it names the group's optimizer-state file).
    pub name: String,
    /// Factor on the scheduled learning rate (0 freezes the group's weights; AdamW's moments
    /// still advance).
    pub lr_factor: f64,
    /// The group's gradients.
    pub grads: GradientsParams,
}

impl GradGroup {
    /// A group.
    pub fn new(name: impl Into<String>, lr_factor: f64, grads: GradientsParams) -> Self {
        Self {
            name: name.into(),
            lr_factor,
            grads,
        }
    }
}

/// Whether `name` is usable as a group name.
pub fn valid_group_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

/// Splits `grads` by module path: each float parameter goes to the first group whose prefix
/// matches its dotted path (`backbone` matches `backbone` and `backbone.…`; `""` matches
/// everything). Parameters no prefix matches get no gradient (they are not stepped).
///
/// `groups` is `(name, lr_factor, path prefix)`; every group is returned, possibly empty.
pub fn split_by_path<M: Module>(
    model: &M,
    grads: Gradients,
    groups: &[(&str, f64, &str)],
) -> Vec<GradGroup> {
    let params = param_paths(model);
    let mut ids: Vec<Vec<ParamId>> = vec![Vec::new(); groups.len()];
    for (path, id) in params {
        let matching = groups.iter().position(|(_, _, prefix)| {
            prefix.is_empty()
                || path == *prefix
                || path
                    .strip_prefix(prefix)
                    .is_some_and(|rest| rest.starts_with('.'))
        });
        if let Some(group) = matching {
            ids[group].push(id);
        }
    }
    let mut grads = grads;
    groups
        .iter()
        .zip(ids)
        .map(|((name, factor, _), ids)| {
            GradGroup::new(
                *name,
                *factor,
                GradientsParams::from_params(&mut grads, model, &ids),
            )
        })
        .collect()
}

/// The dotted path and id of every float parameter of `model`, in visiting order.
pub fn param_paths<M: Module>(model: &M) -> Vec<(String, ParamId)> {
    struct Paths {
        path: Vec<String>,
        out: Vec<(String, ParamId)>,
    }
    impl ModuleVisitor for Paths {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.out.push((self.path.join("."), param.id));
        }
    }
    let mut visitor = Paths {
        path: Vec::new(),
        out: Vec::new(),
    };
    model.visit(&mut visitor);
    visitor.out
}

/// The global L2 norm of the gradients of `groups` (parameters of `model`).
pub fn global_grad_norm<M: Module>(model: &M, groups: &[GradGroup]) -> f64 {
    struct Norm<'a> {
        groups: &'a [GradGroup],
        sum: Option<Tensor<1>>,
    }
    impl ModuleVisitor for Norm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            for group in self.groups {
                if let Some(grad) = group.grads.get::<D>(param.id) {
                    let squares = grad.square().sum();
                    self.sum = Some(match self.sum.take() {
                        Some(sum) => sum + squares,
                        None => squares,
                    });
                }
            }
        }
    }
    let mut visitor = Norm { groups, sum: None };
    model.visit(&mut visitor);
    visitor
        .sum
        .map_or(0.0, |sum| (sum.into_scalar::<f32>() as f64).sqrt())
}

/// Multiplies every gradient of `groups` by `scale`.
pub fn scale_grads<M: Module>(model: &M, groups: &mut [GradGroup], scale: f64) {
    struct Scale<'a> {
        groups: &'a mut [GradGroup],
        scale: f64,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            for group in self.groups.iter_mut() {
                if let Some(grad) = group.grads.remove::<D>(param.id) {
                    group.grads.register(param.id, grad.mul_scalar(self.scale));
                }
            }
        }
    }
    model.visit(&mut Scale { groups, scale });
}

/// One AdamW per parameter group, created on a group's first step.
#[derive(Clone)]
pub struct GroupOptimizers {
    config: OptimConfig,
    groups: BTreeMap<String, ModuleOptimizer>,
}

impl GroupOptimizers {
    /// No groups yet.
    pub fn new(config: &OptimConfig) -> Self {
        Self {
            config: config.clone(),
            groups: BTreeMap::new(),
        }
    }

    /// The config.
    pub fn config(&self) -> &OptimConfig {
        &self.config
    }

    /// Group names with an optimizer, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.groups.keys().map(String::as_str)
    }

    /// The optimizer of `name`, if it has stepped (or was loaded).
    pub fn get(&self, name: &str) -> Option<&ModuleOptimizer> {
        self.groups.get(name)
    }

    /// Installs `optimizer` (e.g. loaded from a checkpoint) for `name`.
    pub fn insert(&mut self, name: impl Into<String>, optimizer: ModuleOptimizer) {
        self.groups.insert(name.into(), optimizer);
    }

    /// Clips `groups` to the configured global norm; returns the norm before clipping.
    pub fn clip<M: Module>(&self, model: &M, groups: &mut [GradGroup]) -> f64 {
        let norm = global_grad_norm(model, groups);
        if let Some(max) = self.config.grad_clip_norm
            && norm.is_finite()
            && norm > max
        {
            scale_grads(model, groups, max / (norm + 1e-6));
        }
        norm
    }

    /// Steps every group at `lr · factor`; returns the updated model.
    ///
    /// # Panics
    /// When a group name is not [`valid_group_name`] or appears twice.
    pub fn step<M: Module>(&mut self, model: M, lr: f64, groups: Vec<GradGroup>) -> M {
        let mut model = model;
        let mut seen = Vec::with_capacity(groups.len());
        for group in groups {
            assert!(
                valid_group_name(&group.name),
                "invalid parameter-group name {:?}",
                group.name
            );
            assert!(
                !seen.contains(&group.name),
                "parameter group {:?} returned twice",
                group.name
            );
            if group.grads.is_empty() {
                seen.push(group.name);
                continue;
            }
            let optimizer = self
                .groups
                .entry(group.name.clone())
                .or_insert_with(|| self.config.adamw());
            model = optimizer.step(lr * group.lr_factor, model, group.grads);
            seen.push(group.name);
        }
        model
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn defaults_follow_dino_but_for_a_backbone_trained_from_scratch() {
        let c: OptimConfig = stalefusion_config::from_str("", Path::new("o.toml")).unwrap();
        assert_eq!(c, OptimConfig::default());
        assert_eq!(c.weight_decay, 1e-4);
        // DINO's 0.1 is for an ImageNet backbone; ours starts from random weights.
        assert_eq!(c.backbone_lr_factor, 1.0);
        assert_eq!(c.schedule.lr, 1e-4);
        assert!(c.validate().is_ok());
    }

    #[test]
    fn unknown_key_is_an_error_naming_the_key() {
        let text = "weight_decay = 1e-4\ngrad_clip = 0.1\n";
        let e = stalefusion_config::from_str::<OptimConfig>(text, Path::new("configs/o.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("configs/o.toml"), "{e}");
        assert!(e.contains("grad_clip"), "{e}");
        assert!(e.contains("line 2"), "{e}");
        let text = "[schedule]\nlr = 1e-4\nwarmpu_steps = 3\n";
        let e = stalefusion_config::from_str::<OptimConfig>(text, Path::new("configs/o.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("schedule.warmpu_steps"), "{e}");
    }

    #[test]
    fn validate_names_the_key() {
        let mut c = OptimConfig {
            grad_clip_norm: Some(-1.0),
            ..OptimConfig::default()
        };
        assert!(c.validate().unwrap_err().contains("grad_clip_norm"));
        c.grad_clip_norm = Some(0.1);
        c.schedule.lr = f64::NAN;
        assert!(c.validate().unwrap_err().starts_with("schedule.lr"));
    }

    #[test]
    fn group_names() {
        assert!(valid_group_name("backbone"));
        assert!(valid_group_name("rest-2_x"));
        assert!(!valid_group_name(""));
        assert!(!valid_group_name("a/b"));
        assert!(!valid_group_name("a.b"));
    }
}
