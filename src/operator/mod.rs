//! Linear operators the solvers work with: the one [`LinearOperator`] trait (apply and adjoint),
//! the spatially-variant blur `H` of Eq. (15) with its adjoint Eq. (19) over the PSF grid
//! (`sv_conv`), `H` of Eq. (5) with every pixel's own PSF from the dwell points (`pixel_psf`),
//! the [`Domain`] of the estimate both use, `H` with one PSF everywhere (`conv`, one
//! neighbourhood of pixel-by-pixel Richardson-Lucy), the image gradient of the TV term
//! (`gradient`), operators composed from operators (`compose`: the normal operator `A* W A` and
//! sums, from which solvers build their systems for any `H`, and an operator timing its own
//! applications), and the [`dot_test`] every operator is checked with.

pub mod compose;
pub mod conv;
pub mod domain;
mod fft;
pub mod gradient;
pub mod pixel_psf;
pub mod reduce;
mod simd;
pub mod sv_conv;
mod sv_tiled;

pub use compose::{Gram, Sum, Timed};
pub use conv::Convolution;
pub use domain::{Boundary, Domain};
pub use fft::fast_len;
pub(crate) use fft::{Fft2, Planner, Work};
pub use gradient::{Gradient, GradientGram};
pub use pixel_psf::PixelPsf;
pub use reduce::dot;
pub use sv_conv::{ConvPath, SvConv, DIRECT_MAX_K};

use rand::{Rng, SeedableRng};

/// A linear map from `domain_len()` to `range_len()` values (f32, row-major images).
pub trait LinearOperator: Sync {
    fn domain_len(&self) -> usize;
    fn range_len(&self) -> usize;
    /// `y = A x` (`y` is overwritten).
    fn apply(&self, x: &[f32], y: &mut [f32]);
    /// `x = A* y` (`x` is overwritten).
    fn adjoint(&self, y: &[f32], x: &mut [f32]);
    /// `y = A x`, returning `x . y` (what conjugate gradients asks of its system each
    /// iteration); an operator that can form the product in the pass that writes `y` overrides
    /// it to save a pass over both vectors.
    fn apply_dot(&self, x: &[f32], y: &mut [f32]) -> f64 {
        self.apply(x, y);
        dot(x, y)
    }
}

/// `buffer` as a vector of `n` values for a caller to overwrite: its own memory where it holds
/// `n` values (what it held stays, new entries 0), else a fresh zeroed vector, whose pages the
/// system maps when first written. Solvers that run one after another on frames of one size
/// (the channels of an image, the tiles of a frame) pass their vectors on with it, so that
/// each run after the first works in memory already mapped rather than faulting a frame's
/// pages in afresh and unmapping them after.
pub fn reuse_buffer(mut buffer: Vec<f32>, n: usize) -> Vec<f32> {
    if buffer.capacity() < n {
        return vec![0.0; n];
    }
    buffer.resize(n, 0.0);
    buffer
}

/// A reference to an operator is the operator (so compositions can hold either).
impl<T: LinearOperator + ?Sized> LinearOperator for &T {
    fn domain_len(&self) -> usize {
        (**self).domain_len()
    }
    fn range_len(&self) -> usize {
        (**self).range_len()
    }
    fn apply(&self, x: &[f32], y: &mut [f32]) {
        (**self).apply(x, y)
    }
    fn adjoint(&self, y: &[f32], x: &mut [f32]) {
        (**self).adjoint(y, x)
    }
    fn apply_dot(&self, x: &[f32], y: &mut [f32]) -> f64 {
        (**self).apply_dot(x, y)
    }
}

/// The adjoint test `<A x, y> = <x, A* y>` on uniform random `x`, `y` in [-1, 1] from `seed`;
/// returns the relative mismatch `|<Ax,y> - <x,A*y>| / max(|<Ax,y>|, |<x,A*y>|)`.
pub fn dot_test(op: &dyn LinearOperator, seed: u64) -> f64 {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let x: Vec<f32> = (0..op.domain_len())
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let y: Vec<f32> = (0..op.range_len())
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut ax = vec![0.0; op.range_len()];
    let mut aty = vec![0.0; op.domain_len()];
    op.apply(&x, &mut ax);
    op.adjoint(&y, &mut aty);
    let (l, r) = (dot(&ax, &y), dot(&x, &aty));
    (l - r).abs() / l.abs().max(r.abs()).max(f64::MIN_POSITIVE)
}
