//! Run-time CPU feature detection for the kernels built for several instruction sets (the TPS
//! kernel sums, the LU row updates, the BVH's batch casts). Each kernel is one `#[inline(always)]`
//! function compiled again under `#[target_feature]`; these functions pick the build. The results
//! are the same on every path (the kernels use no fused or reassociated arithmetic).

/// The widest instruction set the TPS kernels are compiled for that this CPU has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Isa {
    /// x86-64 AVX-512F.
    Avx512,
    /// x86-64 AVX2 with FMA.
    Avx2,
    /// Anything else: the portable build.
    Portable,
}

/// [`Isa`] of this CPU (the detection is cached by the standard library).
pub(crate) fn isa() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Isa::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return Isa::Avx2;
        }
    }
    Isa::Portable
}

/// Whether this CPU has x86-64 AVX2 (always false elsewhere).
#[inline]
pub(crate) fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
