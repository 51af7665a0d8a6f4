//! Helpers for writing a fused op on Flex: reading a tensor's Flex primitive, plain or under
//! autodiff, so an op can run its own kernel there and hand the tensor back otherwise.

use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::flex::FlexTensor;
use burn::backend::{
    Autodiff, DispatchAutodiffContext, DispatchKindConversion, DispatchTensor, Flex,
};
use burn::prelude::*;

/// Whether (and with which checkpointing strategy) `tensor` is tracked by autodiff.
pub fn autodiff_context<const D: usize>(tensor: &Tensor<D>) -> DispatchAutodiffContext {
    tensor.clone().into_dispatch().autodiff
}

/// The plain Flex primitive of `tensor`, if it is one.
pub fn as_flex<const D: usize>(tensor: &Tensor<D>) -> Option<FlexTensor> {
    tensor.clone().try_into_primitive::<Flex>().ok()
}

/// A float primitive of Flex under autodiff with checkpointing strategy `C`.
pub type AdTensor<C> = burn::backend::tensor::FloatTensor<Autodiff<Flex, C>>;

/// The autodiff primitive of a tensor; a plain Flex tensor becomes an untracked constant.
pub fn as_autodiff<const D: usize, C>(tensor: &Tensor<D>) -> Option<AdTensor<C>>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    tensor
        .clone()
        .try_into_primitive::<Autodiff<Flex, C>>()
        .ok()
        .or_else(|| as_flex(tensor).map(AdTensor::<C>::new))
}
