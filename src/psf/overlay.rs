//! The PSF overlay of the paper's Fig. 9 and 10: each grid PSF's trace drawn in red at its grid
//! point over the image (its gray levels as they are, scaled to its maximum and not dimmed), and
//! magnified insets of the PSFs at the frame's corners and centre, each over its own grid point
//! with a scale bar in image pixels, so a user sees both the blur across the frame and the shape
//! of a few PSFs. The overlay keeps the image's size, so it lies pixel for pixel on the image.

use super::PsfGrid;
use crate::charts::{self, Canvas, Rect};
use crate::io::image::{Image, SampleDepth};
use crate::Result;

/// Frames smaller than this many pixels on their short side get no insets (they would hide it).
const MIN_SIDE_FOR_INSETS: usize = 200;
/// Height of the band under an inset's kernel that holds its scale bar.
const BAR_BAND: i32 = 20;
/// Room an inset keeps beside its scale bar for the bar's margins and its label.
const BAR_LABEL_W: i32 = 60;

/// A magnified PSF drawn over the overlay.
#[derive(Debug, Clone, PartialEq)]
pub struct Inset {
    /// Where it is drawn, frame included.
    pub rect: Rect,
    /// The grid point shown: row, column.
    pub grid_point: (usize, usize),
    /// Kernel pixels per side shown (centred on zero displacement).
    pub crop: usize,
    /// Screen pixels per kernel pixel.
    pub magnification: usize,
    /// Length of the scale bar in image pixels.
    pub bar_px: usize,
}

impl Inset {
    /// Top-left corner of the magnified kernel (centred across the inset).
    fn kernel_origin(&self) -> (i32, i32) {
        let shown = (self.crop * self.magnification) as i32;
        (
            self.rect.x0 + (self.rect.x1 - self.rect.x0 - shown) / 2,
            self.rect.y0 + 2,
        )
    }
}

/// The insets of `grid`'s frame: the grid points nearest the four corners and the centre (fewer
/// on a small grid), each as large as a fifth of the frame's short side allows, placed over its
/// grid point and kept inside the frame. None on a frame under 200 pixels.
pub fn insets(grid: &PsfGrid) -> Vec<Inset> {
    let (w, h) = (grid.width, grid.height);
    if w.min(h) < MIN_SIDE_FOR_INSETS || grid.gx() == 0 || grid.gy() == 0 {
        return Vec::new();
    }
    let side = (w.min(h) / 5) as i32;
    let (gy, gx) = (grid.gy() - 1, grid.gx() - 1);
    let mut picks: Vec<(usize, usize)> = Vec::new();
    for p in [(0, 0), (0, gx), (gy, 0), (gy, gx), (gy / 2, gx / 2)] {
        if !picks.contains(&p) {
            picks.push(p);
        }
    }
    let (k, rad) = (grid.k, grid.radius() as i32);
    picks
        .into_iter()
        .map(|(iy, ix)| {
            let kern = grid.kernel(iy, ix);
            let max = kern.iter().copied().fold(0.0f32, f32::max);
            let reach = kern
                .iter()
                .enumerate()
                .filter(|(_, &v)| max > 0.0 && v > 0.01 * max)
                .map(|(j, _)| {
                    let (dx, dy) = ((j % k) as i32 - rad, (j / k) as i32 - rad);
                    dx.abs().max(dy.abs())
                })
                .max()
                .unwrap_or(0);
            let half = (reach + 1).clamp(2, rad.max(2));
            let crop = (2 * half + 1).min(k as i32).max(1) as usize;
            let magnification = ((side - 4) / crop as i32).max(1) as usize;
            let shown = (crop * magnification) as i32;
            let bar_px = [100, 50, 20, 10, 5, 2, 1]
                .into_iter()
                .find(|&l| l as f64 <= 0.6 * crop as f64)
                .unwrap_or(1);
            // Wide enough for the bar and its label beside it.
            let bw = (shown + 4).max((bar_px * magnification) as i32 + BAR_LABEL_W);
            let bh = shown + 4 + BAR_BAND;
            let (cx, cy) = (grid.grid_x[ix] as i32, grid.grid_y[iy] as i32);
            let x0 = (cx - bw / 2).clamp(4, (w as i32 - 4 - bw).max(4));
            let y0 = (cy - bh / 2).clamp(4, (h as i32 - 4 - bh).max(4));
            Inset {
                rect: Rect::new(x0, y0, bw, bh),
                grid_point: (iy, ix),
                crop,
                magnification,
                bar_px,
            }
        })
        .collect()
}

/// Black through red and yellow to white, for `t` in [0, 1].
fn heat(t: f32) -> [f32; 3] {
    [
        (3.0 * t).clamp(0.0, 1.0),
        (3.0 * t - 1.0).clamp(0.0, 1.0),
        (3.0 * t - 2.0).clamp(0.0, 1.0),
    ]
}

/// Renders the overlay as an 8-bit RGB image of the frame's size: the image's luminance, each
/// kernel's trace (scaled to its own maximum, zero displacement at the grid point) blended in
/// red, then the [`insets`].
pub fn render(luminance: &[f32], grid: &PsfGrid) -> Result<Image> {
    let (w, h, k) = (grid.width, grid.height, grid.k);
    let max = luminance
        .iter()
        .copied()
        .fold(f32::MIN, f32::max)
        .max(1e-12);
    let base: Vec<f32> = if luminance.len() == w * h {
        luminance
            .iter()
            .map(|v| (v / max).clamp(0.0, 1.0))
            .collect()
    } else {
        vec![0.0; w * h]
    };
    let mut planes = [base.clone(), base.clone(), base];
    let rad = grid.radius() as isize;
    for iy in 0..grid.gy() {
        for ix in 0..grid.gx() {
            let kern = grid.kernel(iy, ix);
            let kmax = kern.iter().copied().fold(0.0f32, f32::max);
            if kmax <= 0.0 {
                continue;
            }
            let (cx, cy) = (
                grid.grid_x[ix].round() as isize,
                grid.grid_y[iy].round() as isize,
            );
            for (j, &v) in kern.iter().enumerate() {
                let a = (v / kmax).sqrt();
                if a < 0.02 {
                    continue;
                }
                let (x, y) = (cx + (j % k) as isize - rad, cy + (j / k) as isize - rad);
                if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
                    continue;
                }
                let p = y as usize * w + x as usize;
                for (plane, red) in planes.iter_mut().zip([1.0, 0.08, 0.05]) {
                    plane[p] += a * (red - plane[p]);
                }
            }
        }
    }
    let insets = insets(grid);
    let set = |planes: &mut [Vec<f32>; 3], x: i32, y: i32, c: [f32; 3]| {
        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
            for (plane, v) in planes.iter_mut().zip(c) {
                plane[y as usize * w + x as usize] = v;
            }
        }
    };
    for inset in &insets {
        let r = inset.rect;
        for y in r.y0..r.y1 {
            for x in r.x0..r.x1 {
                let frame = x < r.x0 + 1 || x >= r.x1 - 1 || y < r.y0 + 1 || y >= r.y1 - 1;
                set(&mut planes, x, y, if frame { [1.0; 3] } else { [0.0; 3] });
            }
        }
        let kern = grid.kernel(inset.grid_point.0, inset.grid_point.1);
        let kmax = kern.iter().copied().fold(0.0f32, f32::max).max(1e-12);
        let (ox, oy) = inset.kernel_origin();
        let m = inset.magnification as i32;
        let first = (k - inset.crop) / 2;
        for cy in 0..inset.crop {
            for cx in 0..inset.crop {
                let v = kern[(first + cy) * k + first + cx];
                let c = heat((v / kmax).clamp(0.0, 1.0).sqrt());
                for dy in 0..m {
                    for dx in 0..m {
                        set(
                            &mut planes,
                            ox + cx as i32 * m + dx,
                            oy + cy as i32 * m + dy,
                            c,
                        );
                    }
                }
            }
        }
        // The scale bar: `bar_px` image pixels, magnified like the kernel.
        let bar = inset.bar_px as i32 * m;
        let bar_y = r.y1 - BAR_BAND / 2;
        for y in bar_y - 1..=bar_y + 1 {
            for x in r.x0 + 6..r.x0 + 6 + bar {
                set(&mut planes, x, y, [1.0; 3]);
            }
        }
    }
    let [r, g, b] = planes;
    let image = Image::new(w, h, vec![r, g, b], SampleDepth::U8);
    if insets.is_empty() {
        return Ok(image);
    }
    let mut canvas = Canvas::from_image(&image);
    {
        let area = canvas.area();
        for inset in &insets {
            let r = inset.rect;
            let bar = (inset.bar_px * inset.magnification) as i32;
            charts::text(
                &area,
                &format!("{} px", inset.bar_px),
                13.0,
                &plotters::prelude::WHITE,
                (r.x0 + 12 + bar, r.y1 - BAR_BAND / 2 - 7),
            )?;
        }
    }
    Ok(canvas.into_image())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::charts::tests::dark_pixels;

    /// A 3 x 3 grid over a 320 x 240 frame whose PSFs are horizontal streaks of `length` pixels.
    fn streaks(length: usize) -> PsfGrid {
        let k = 21;
        let mut kernel = vec![0.0f32; k * k];
        for x in 0..length {
            kernel[(k / 2) * k + k / 2 + x] = 1.0 / length as f32;
        }
        PsfGrid {
            width: 320,
            height: 240,
            grid_x: vec![0.0, 160.0, 319.0],
            grid_y: vec![0.0, 120.0, 239.0],
            k,
            kernels: kernel.repeat(9),
        }
    }

    #[test]
    fn corners_and_centre_get_magnified_insets_with_a_scale_bar() {
        let grid = streaks(6);
        let found = insets(&grid);
        let points: Vec<_> = found.iter().map(|i| i.grid_point).collect();
        assert_eq!(points, vec![(0, 0), (0, 2), (2, 0), (2, 2), (1, 1)]);
        let frame = Rect::new(0, 0, 320, 240);
        for (i, a) in found.iter().enumerate() {
            assert!(a.rect.inside(&frame), "{a:?}");
            assert!(a.magnification >= 2, "{a:?}");
            assert!(a.bar_px >= 1 && a.bar_px <= a.crop, "{a:?}");
            for b in &found[i + 1..] {
                assert!(!a.rect.overlaps(&b.rect), "{a:?} {b:?}");
            }
        }
        // A mid-gray frame with one white pixel: the overlay keeps its gray levels where no
        // PSF or inset is drawn.
        let mut luminance = vec![0.5; 320 * 240];
        luminance[60 * 320 + 100] = 1.0;
        let overlay = render(&luminance, &grid).unwrap();
        assert_eq!((overlay.width, overlay.height), (320, 240));
        let at = |x: i32, y: i32, c: usize| overlay.channels[c][y as usize * 320 + x as usize];
        for c in 0..3 {
            assert_eq!(at(100, 60, c), 1.0, "the brightest pixel");
            assert!((at(150, 60, c) - 0.5).abs() < 0.01, "gray, not dimmed");
        }
        for inset in &found {
            let r = inset.rect;
            // The frame is white, the background black.
            assert_eq!((at(r.x0, r.y0, 1), at(r.x0 + 3, r.y0 + 3, 1)), (1.0, 0.0));
            // The streak's pixels, magnified: its start at zero displacement, its end 5 px on.
            let (ox, oy) = inset.kernel_origin();
            let m = inset.magnification as i32;
            let centre = (inset.crop / 2) as i32;
            for dx in [0, 5] {
                let (x, y) = (ox + (centre + dx) * m + m / 2, oy + centre * m + m / 2);
                assert!(at(x, y, 0) > 0.9, "{inset:?} at +{dx}");
            }
            assert_eq!(at(ox + (centre - 1) * m + m / 2, oy + centre * m, 0), 0.0);
            // The bar and its text, white on the black band.
            let band = Rect::new(r.x0 + 2, r.y1 - BAR_BAND, r.x1 - r.x0 - 4, BAR_BAND - 2);
            let white = (band.y0..band.y1)
                .flat_map(|y| (band.x0..band.x1).map(move |x| (x, y)))
                .filter(|&(x, y)| at(x, y, 1) > 0.8)
                .count();
            let bar = inset.bar_px * inset.magnification * 3;
            assert!(white > bar + 10, "bar and label: {white} white pixels");
            // Nothing of the label spills right of the inset's frame.
            let beside = Rect::new(r.x1, r.y1 - BAR_BAND, (320 - r.x1).min(12), BAR_BAND);
            let spilt = (beside.y0..beside.y1)
                .flat_map(|y| (beside.x0..beside.x1).map(move |x| (x, y)))
                .filter(|&(x, y)| at(x, y, 1) > 0.55)
                .count();
            assert_eq!(spilt, 0, "{inset:?}");
        }
        // The trace of the grid point at the left edge's middle (no inset there) is red.
        assert!(at(3, 120, 0) > 0.9 && at(3, 120, 1) < 0.2);
        assert!(dark_pixels(&overlay, &Rect::new(0, 0, 320, 240), 0.05) > 0);
    }

    #[test]
    fn small_frames_get_traces_only() {
        let mut grid = streaks(4);
        grid.width = 160;
        grid.height = 120;
        grid.grid_x = vec![0.0, 80.0, 159.0];
        grid.grid_y = vec![0.0, 60.0, 119.0];
        assert!(insets(&grid).is_empty());
        let overlay = render(&vec![0.5; 160 * 120], &grid).unwrap();
        let red = |x: usize, y: usize| overlay.channels[0][y * 160 + x];
        assert!(red(82, 60) > 0.9 && overlay.channels[1][60 * 160 + 82] < 0.2);
        assert_eq!(red(40, 30), 1.0);
    }
}
