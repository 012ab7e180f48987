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
