//! The instruction set the multiversioned kernels run.
//!
//! On x86-64 each kernel loop is compiled three times (AVX-512F, AVX2 and the baseline SSE2
//! target) and the best one the CPU has runs. The versions sum in different orders, so their
//! results differ in the last bits; a cap lets one machine run the others' paths:
//! `STALEFUSION_ISA` (`best`, `avx2` or `baseline`), read once, or [`set_isa_cap`]. The cap only
//! lowers: `avx2` on a CPU without AVX2 runs the baseline.
//!
//! Burn's own matrix products (the `gemm` crate) pick their instruction set by themselves and
//! are not capped here.

use crate::switch::PathSwitch;

static CAP: PathSwitch = PathSwitch::new("STALEFUSION_ISA", &["best", "avx2", "baseline"]);

/// The highest instruction set the kernels may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum IsaCap {
    /// The best the CPU has (AVX-512F where present).
    Best,
    /// At most AVX2.
    Avx2,
    /// The baseline target only (SSE2 on x86-64).
    Baseline,
}

/// An instruction set a kernel version is compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F (16-wide f32).
    Avx512,
    /// AVX2 with FMA (8-wide f32).
    Avx2,
    /// The compilation target's baseline (4-wide SSE2 on x86-64).
    Baseline,
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Isa::Avx512 => "AVX-512F",
            Isa::Avx2 => "AVX2",
            Isa::Baseline if cfg!(target_arch = "x86_64") => "baseline (SSE2)",
            Isa::Baseline => "baseline",
        })
    }
}

/// The cap in force: the last [`set_isa_cap`], else `STALEFUSION_ISA`, else [`IsaCap::Best`].
pub fn isa_cap() -> IsaCap {
    match CAP.get() {
        0 => IsaCap::Best,
        1 => IsaCap::Avx2,
        _ => IsaCap::Baseline,
    }
}

/// Caps the instruction set for the whole process (tests and benchmarks).
pub fn set_isa_cap(cap: IsaCap) {
    CAP.set(match cap {
        IsaCap::Best => 0,
        IsaCap::Avx2 => 1,
        IsaCap::Baseline => 2,
    });
}

/// The instruction set the kernels run now: the best the CPU has under the cap.
///
/// [`Isa::Avx512`] and [`Isa::Avx2`] are only returned where the CPU has them, which is what
/// makes calling the matching `#[target_feature]` version sound.
#[inline]
pub fn active_isa() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        let cap = isa_cap();
        if cap == IsaCap::Best && std::arch::is_x86_feature_detected!("avx512f") {
            return Isa::Avx512;
        }
        if cap <= IsaCap::Avx2 && std::arch::is_x86_feature_detected!("avx2") {
            return Isa::Avx2;
        }
    }
    Isa::Baseline
}

/// Defines `fn $name` (optionally generic over one parameter) whose body is compiled three
/// times — for AVX-512F, for AVX2 and for the baseline target — and runs the version
/// [`active_isa`] names. The bodies are written to auto-vectorize; the functions they call
/// must be `#[inline(always)]` to be compiled for the same instruction set.
///
/// Exported for the kernels of other crates (the deformable attention's).
#[macro_export]
macro_rules! multiversioned {
    (
        $(#[$meta:meta])*
        fn $name:ident $(<$g:ident: $bound:ident>)? ($($arg:ident: $ty:ty),* $(,)?)
        $(-> $ret:ty)? $body:block
    ) => {
        $(#[$meta])*
        fn $name $(<$g: $bound>)? ($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn generic $(<$g: $bound>)? ($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn avx512 $(<$g: $bound>)? ($($arg: $ty),*) $(-> $ret)? {
                    generic $(::<$g>)? ($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                fn avx2 $(<$g: $bound>)? ($($arg: $ty),*) $(-> $ret)? {
                    generic $(::<$g>)? ($($arg),*)
                }
                match $crate::isa::active_isa() {
                    // SAFETY: `active_isa` names AVX-512F only where the CPU has it.
                    $crate::isa::Isa::Avx512 => return unsafe { avx512 $(::<$g>)? ($($arg),*) },
                    // SAFETY: likewise for AVX2.
                    $crate::isa::Isa::Avx2 => return unsafe { avx2 $(::<$g>)? ($($arg),*) },
                    $crate::isa::Isa::Baseline => {}
                }
            }
            generic $(::<$g>)? ($($arg),*)
        }
    };
}

/// Serializes the tests that set the process-wide cap, and restores it afterwards; a test that
/// compares two runs bit for bit holds one too, so the cap cannot change between its runs.
#[cfg(test)]
pub(crate) struct CapGuard(
    #[allow(dead_code)] std::sync::MutexGuard<'static, ()>,
    IsaCap,
);

#[cfg(test)]
impl CapGuard {
    pub(crate) fn new() -> Self {
        static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let guard = LOCK.lock().unwrap_or_else(|e| e.into_inner());
        Self(guard, isa_cap())
    }
}

#[cfg(test)]
impl Drop for CapGuard {
    fn drop(&mut self) {
        set_isa_cap(self.1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cap_only_lowers_the_instruction_set() {
        let _guard = CapGuard::new();
        set_isa_cap(IsaCap::Baseline);
        assert_eq!(active_isa(), Isa::Baseline);
        set_isa_cap(IsaCap::Avx2);
        let capped = active_isa();
        assert_ne!(capped, Isa::Avx512);
        set_isa_cap(IsaCap::Best);
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = std::arch::is_x86_feature_detected!("avx2");
            let avx512 = std::arch::is_x86_feature_detected!("avx512f");
            assert_eq!(capped == Isa::Avx2, avx2);
            let best = match (avx512, avx2) {
                (true, _) => Isa::Avx512,
                (false, true) => Isa::Avx2,
                (false, false) => Isa::Baseline,
            };
            assert_eq!(active_isa(), best);
        }
    }
}
