//! Wider vector instructions for the operators' own loops (the weighting, the products with
//! the PSF spectra, the accumulation and the transposes around the FFTs), chosen when the
//! program runs: the release build targets any x86-64, whose 128-bit instructions leave half of
//! a current core's vector width unused. An operator keeps a copy of its hot function compiled
//! for AVX2 and FMA (`#[target_feature]`, with what it calls marked `#[inline(always)]` so it
//! is compiled for them too) and calls it when [`wide`] says the processor has them. The FFTs
//! choose their instructions inside `rustfft`. Results may differ from the 128-bit code's by
//! the rounding of fused multiply-adds, not more.

/// Whether this processor runs AVX2 and FMA (the standard library caches the answer).
#[inline(always)]
pub(crate) fn wide() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
