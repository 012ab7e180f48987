//! A small line-chart rasteriser for the crate's plots, the simulator's tracking study
//! (`simulate::study`, Fig. 4-5) and the accuracy benchmark's chart (`accuracy::report`): panels
//! with axes, ticks, labels (a built-in 5 x 7 bitmap font, upper case), polylines and a legend,
//! rendered to an RGB [`Image`] that the shared image writer saves as PNG. It needs no font files
//! and no plotting dependency.

use crate::io::image::{Image, SampleDepth};

pub type Rgb = [u8; 3];
pub const BLACK: Rgb = [0, 0, 0];
pub const BLUE: Rgb = [31, 119, 180];
pub const ORANGE: Rgb = [255, 127, 14];
pub const RED: Rgb = [214, 39, 40];
pub const GREEN: Rgb = [44, 160, 44];

/// Glyph rows, 5 bits each (bit 4 is the leftmost column).
const FONT: &[(char, [u8; 7])] = &[
    ('0', [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E]),
    ('1', [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E]),
    ('2', [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F]),
    ('3', [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E]),
    ('4', [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02]),
    ('5', [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E]),
    ('6', [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E]),
    ('7', [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08]),
    ('8', [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E]),
    ('9', [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C]),
    ('.', [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C]),
    ('-', [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00]),
    ('%', [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03]),
    ('+', [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00]),
    ('(', [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02]),
    (')', [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08]),
    ('/', [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00]),
    (':', [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00]),
    (',', [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08]),
    ('=', [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00]),
    ('A', [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11]),
    ('B', [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E]),
    ('C', [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E]),
    ('D', [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C]),
    ('E', [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F]),
    ('F', [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10]),
    ('G', [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F]),
    ('H', [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11]),
    ('I', [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E]),
    ('J', [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C]),
    ('K', [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11]),
    ('L', [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F]),
    ('M', [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11]),
    ('N', [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11]),
    ('O', [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E]),
    ('P', [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10]),
    ('Q', [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D]),
    ('R', [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11]),
    ('S', [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E]),
    ('T', [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04]),
    ('U', [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E]),
    ('V', [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04]),
    ('W', [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A]),
    ('X', [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11]),
    ('Y', [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04]),
    ('Z', [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F]),
];

/// An RGB raster, white to start with.
pub struct Chart {
    width: usize,
    height: usize,
    pixels: Vec<Rgb>,
}

impl Chart {
    pub fn new(width: usize, height: usize) -> Self {
        Chart {
            width,
            height,
            pixels: vec![[255; 3]; width * height],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            self.pixels[y as usize * self.width + x as usize] = c;
        }
    }

    /// A line of `thickness` pixels between two points.
    pub fn line(&mut self, p: [f64; 2], q: [f64; 2], c: Rgb, thickness: i64) {
        let steps = (q[0] - p[0]).abs().max((q[1] - p[1]).abs()).ceil().max(1.0) as usize;
        let (lo, hi) = (-(thickness - 1) / 2, thickness / 2);
        for i in 0..=steps {
            let u = i as f64 / steps as f64;
            let x = (p[0] + u * (q[0] - p[0])).round() as i64;
            let y = (p[1] + u * (q[1] - p[1])).round() as i64;
            for dy in lo..=hi {
                for dx in lo..=hi {
                    self.set(x + dx, y + dy, c);
                }
            }
        }
    }

    /// Width in pixels of `text` at `scale`.
    pub fn text_width(text: &str, scale: i64) -> i64 {
        text.chars().count() as i64 * 6 * scale
    }

    /// Text with its top-left corner at `(x, y)`; lower case is drawn as upper case and glyphs
    /// the font lacks as blanks.
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: i64, c: Rgb) {
        for (i, ch) in text.chars().enumerate() {
            let up = ch.to_ascii_uppercase();
            let Some((_, rows)) = FONT.iter().find(|(g, _)| *g == up) else {
                continue;
            };
            let x0 = x + i as i64 * 6 * scale;
            for (r, bits) in rows.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                self.set(x0 + col * scale + sx, y + r as i64 * scale + sy, c);
                            }
                        }
                    }
                }
            }
        }
    }

    /// The chart as an 8-bit RGB image.
    pub fn into_image(self) -> Image {
        let plane = |k: usize| {
            self.pixels
                .iter()
                .map(|p| f32::from(p[k]) / 255.0)
                .collect()
        };
        Image {
            width: self.width,
            height: self.height,
            channels: vec![plane(0), plane(1), plane(2)],
            depth: SampleDepth::U8,
            metadata: Default::default(),
        }
    }
}

/// Tick positions at a 1-2-5 step giving at most about six ticks over `[lo, hi]`.
fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let raw = (hi - lo) / 6.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|k| k * mag)
        .find(|&s| s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

fn label(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

/// One set of axes on a chart: a pixel rectangle showing `x` by `y` data ranges.
pub struct Panel {
    pub left: f64,
    pub top: f64,
    pub right: f64,
    pub bottom: f64,
    pub x: [f64; 2],
    pub y: [f64; 2],
}

impl Panel {
    /// Data point to pixel.
    pub fn map(&self, p: [f64; 2]) -> [f64; 2] {
        [
            self.left + (p[0] - self.x[0]) / (self.x[1] - self.x[0]) * (self.right - self.left),
            self.bottom - (p[1] - self.y[0]) / (self.y[1] - self.y[0]) * (self.bottom - self.top),
        ]
    }

    /// Frame, ticks with labels, title above and axis labels.
    pub fn axes(&self, chart: &mut Chart, title: &str, x_label: &str, y_label: &str) {
        let (l, t, r, b) = (self.left, self.top, self.right, self.bottom);
        for (p, q) in [
            ([l, t], [r, t]),
            ([r, t], [r, b]),
            ([r, b], [l, b]),
            ([l, b], [l, t]),
        ] {
            chart.line(p, q, BLACK, 1);
        }
        for v in ticks(self.x[0], self.x[1]) {
            let px = self.map([v, self.y[0]])[0];
            chart.line([px, b], [px, b + 5.0], BLACK, 1);
            let s = label(v);
            chart.text(
                px as i64 - Chart::text_width(&s, 1) / 2,
                b as i64 + 9,
                &s,
                1,
                BLACK,
            );
        }
        for v in ticks(self.y[0], self.y[1]) {
            let py = self.map([self.x[0], v])[1];
            chart.line([l - 5.0, py], [l, py], BLACK, 1);
            let s = label(v);
            chart.text(
                l as i64 - 9 - Chart::text_width(&s, 1),
                py as i64 - 3,
                &s,
                1,
                BLACK,
            );
        }
        chart.text(l as i64, t as i64 - 40, title, 2, BLACK);
        chart.text(l as i64, t as i64 - 16, y_label, 1, BLACK);
        let xw = Chart::text_width(x_label, 1);
        chart.text(
            ((l + r) / 2.0) as i64 - xw / 2,
            b as i64 + 24,
            x_label,
            1,
            BLACK,
        );
    }

    /// A polyline through data points (callers choose ranges that hold the data).
    pub fn polyline(&self, chart: &mut Chart, points: &[[f64; 2]], c: Rgb, thickness: i64) {
        for pair in points.windows(2) {
            chart.line(self.map(pair[0]), self.map(pair[1]), c, thickness);
        }
    }

    /// Legend entries stacked in the top-left corner inside the frame.
    pub fn legend(&self, chart: &mut Chart, entries: &[(&str, Rgb)]) {
        for (i, (name, c)) in entries.iter().enumerate() {
            let y = self.top + 12.0 + 14.0 * i as f64;
            chart.line([self.left + 10.0, y], [self.left + 30.0, y], *c, 3);
            chart.text(self.left as i64 + 36, y as i64 - 3, name, 1, BLACK);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_inside_the_range() {
        assert_eq!(ticks(0.0, 10.0), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = ticks(-1.3, 2.7);
        assert_eq!(t.first(), Some(&-1.0));
        assert!(t.iter().all(|v| (-1.3..=2.7).contains(v)));
        assert_eq!(label(0.5), "0.5");
        assert_eq!(label(-0.0), "0");
    }

    #[test]
    fn text_and_lines_mark_pixels() {
        let mut c = Chart::new(40, 20);
        c.text(1, 1, "1%", 1, BLACK);
        c.line([0.0, 15.0], [39.0, 15.0], RED, 1);
        let img = c.into_image();
        // '1' has its top pixel at column 2 of the glyph.
        assert_eq!(img.channels[0][40 + 3], 0.0);
        assert!(img.channels[1][15 * 40..16 * 40].iter().all(|&g| g < 0.2));
        assert_eq!(img.channels[0][0], 1.0);
    }
}
