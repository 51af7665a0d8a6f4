//! Fused CPU kernels for the model crates: each runs as one op (with a hand-written backward
//! under autodiff) where its inputs are `f32` tensors on Flex, and falls back to the composed
//! Burn ops on every other backend, so results agree everywhere to float tolerance.

pub mod conv;
pub mod flex;
mod gemm;
pub mod isa;
pub mod norm_act;
pub mod resample;
mod switch;
pub mod zeros;
