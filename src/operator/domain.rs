//! Where the unknown image lives relative to the observed frame ([`Boundary`]), shared by the
//! blur operators: the frame grown by a margin on every side, and the crop and edge extension
//! between the two.

use serde::{Deserialize, Serialize};

/// Where the unknown image lives relative to the observed frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Boundary {
    /// `u` on the frame enlarged by the PSF radius (no ringing at the frame edge).
    #[default]
    Enlarged,
    /// `u` on the frame, zero outside.
    Frame,
}

/// A `width` x `height` frame and the domain of the estimate around it: the frame grown by
/// `pad` pixels on every side (row-major, `(width + 2 pad) x (height + 2 pad)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Domain {
    pub width: usize,
    pub height: usize,
    pub pad: usize,
}

impl Domain {
    /// The domain for `boundary` with PSFs of radius `radius`.
    pub fn new(width: usize, height: usize, boundary: Boundary, radius: usize) -> Self {
        let pad = match boundary {
            Boundary::Enlarged => radius,
            Boundary::Frame => 0,
        };
        Domain { width, height, pad }
    }

    /// Domain width and height.
    pub fn size(&self) -> (usize, usize) {
        (self.width + 2 * self.pad, self.height + 2 * self.pad)
    }

    /// Crops a domain image to the frame.
    pub fn crop(&self, u: &[f32]) -> Vec<f32> {
        let (p, dw) = (self.pad, self.size().0);
        (0..self.height)
            .flat_map(|y| u[(y + p) * dw + p..][..self.width].iter().copied())
            .collect()
    }

    /// [`Self::crop`] in `u`'s own memory: each frame row moved to its place (every row moves
    /// towards the start, so none is overwritten before it is moved), the rest cut off.
    pub fn crop_owned(&self, mut u: Vec<f32>) -> Vec<f32> {
        let (p, dw) = (self.pad, self.size().0);
        assert_eq!(
            u.len(),
            dw * self.size().1,
            "crop: an estimate off the domain"
        );
        let w = self.width;
        for y in 0..self.height {
            let from = (y + p) * dw + p;
            u.copy_within(from..from + w, y * w);
        }
        u.truncate(w * self.height);
        u.shrink_to_fit();
        u
    }

    /// Extends a frame image onto the domain by repeating its edge pixels.
    pub fn extend(&self, z: &[f32]) -> Vec<f32> {
        let p = self.pad as isize;
        let (w, h) = (self.width as isize, self.height as isize);
        let (dw, dh) = self.size();
        let mut u = Vec::with_capacity(dw * dh);
        for y in 0..dh as isize {
            let sy = (y - p).clamp(0, h - 1);
            for x in 0..dw as isize {
                let sx = (x - p).clamp(0, w - 1);
                u.push(z[(sy * w + sx) as usize]);
            }
        }
        u
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_crop_in_the_estimates_own_memory_is_the_crop() {
        for (w, h, pad) in [(7, 5, 3), (6, 4, 0), (1, 1, 2), (9, 2, 1)] {
            let domain = Domain {
                width: w,
                height: h,
                pad,
            };
            let (dw, dh) = domain.size();
            let u: Vec<f32> = (0..dw * dh).map(|i| i as f32 * 0.5 - 3.0).collect();
            let expect = domain.crop(&u);
            assert_eq!(expect.len(), w * h);
            let pointer = u.as_ptr();
            let got = domain.crop_owned(u);
            assert_eq!(got, expect, "{w} x {h}, pad {pad}");
            if pad == 0 {
                assert_eq!(got.as_ptr(), pointer, "nothing to cut: the same memory");
            }
        }
    }
}
