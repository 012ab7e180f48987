//! What the crate's pictures share, drawn with `plotters` into an RGB buffer: the accuracy
//! benchmark's chart (`accuracy::report`), the tracking study's figures (`simulate::study`), the
//! demo's captions (`demo`) and the PSF overlay's insets (`psf::overlay`). Text is set in DejaVu
//! Sans, built into the binary (`src/fonts/`, its Bitstream Vera licence beside it) and handed
//! to plotters' `ab_glyph` renderer, so no system font or font library is needed and every
//! machine draws the same pixels. Beside the canvas: a legend drawn outside the data, labels
//! placed beside their points without covering each other, and the pixel rectangles of what was
//! drawn ([`Layout`]), so tests can check a figure's layout and not only that it was written.

use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle, TextStyle};

use crate::io::image::{Image, SampleDepth};
use crate::{Error, Result};

/// The family name the embedded font is registered under.
const FAMILY: &str = "sans-serif";
static DEJAVU_SANS: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");

pub const INK: RGBColor = RGBColor(20, 20, 20);
pub const GRAY: RGBColor = RGBColor(140, 140, 140);
pub const BLUE: RGBColor = RGBColor(31, 119, 180);
pub const ORANGE: RGBColor = RGBColor(255, 127, 14);
pub const RED: RGBColor = RGBColor(214, 39, 40);
pub const GREEN: RGBColor = RGBColor(44, 160, 44);

/// A drawing area over a [`Canvas`].
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Text of `size` pixels in the embedded font.
pub fn font(size: f64) -> TextStyle<'static> {
    static REGISTER: Once = Once::new();
    REGISTER.call_once(|| {
        let parsed = register_font(FAMILY, FontStyle::Normal, DEJAVU_SANS).is_ok();
        assert!(parsed, "the embedded font parses");
    });
    TextStyle::from((FAMILY, size).into_font()).color(&INK)
}

/// A drawing failure as the crate's error (`what`: the picture).
pub fn failed<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> Error {
    move |e| Error::Image {
        source_name: what.into(),
        message: format!("drawing failed: {e:?}"),
    }
}

/// A pixel rectangle, `x1` and `y1` excluded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x0: i32,
    pub y0: i32,
    pub x1: i32,
    pub y1: i32,
}

impl Rect {
    pub fn new(x0: i32, y0: i32, width: i32, height: i32) -> Self {
        Rect {
            x0,
            y0,
            x1: x0 + width,
            y1: y0 + height,
        }
    }

    pub fn contains(&self, (x, y): (i32, i32)) -> bool {
        x >= self.x0 && x < self.x1 && y >= self.y0 && y < self.y1
    }

    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.y0 < o.y1 && o.y0 < self.y1
    }

    pub fn inside(&self, o: &Rect) -> bool {
        self.x0 >= o.x0 && self.x1 <= o.x1 && self.y0 >= o.y0 && self.y1 <= o.y1
    }

    /// Grown by `d` pixels on every side.
    pub fn grown(&self, d: i32) -> Rect {
        Rect {
            x0: self.x0 - d,
            y0: self.y0 - d,
            x1: self.x1 + d,
            y1: self.y1 + d,
        }
    }

    /// The plotting area of a chart (its pixel ranges).
    pub fn of_area<DB: DrawingBackend, CT: plotters::coord::CoordTranslate>(
        area: &DrawingArea<DB, CT>,
    ) -> Rect {
        let (x, y) = area.get_pixel_range();
        Rect {
            x0: x.start,
            y0: y.start,
            x1: x.end,
            y1: y.end,
        }
    }
}

/// What a figure drew where, in canvas pixels.
#[derive(Debug, Clone, Default)]
pub struct Layout {
    /// The plotting area inside the axes of each panel.
    pub plots: Vec<Rect>,
    /// The legends' boxes.
    pub legends: Vec<Rect>,
    /// Each marked data point: panel, name, pixel.
    pub points: Vec<(usize, String, (i32, i32))>,
    /// Text the figure placed itself (titles, labels at points, legend entries, captions).
    pub texts: Vec<(String, Rect)>,
    /// Each panel's x-axis ticks: value and pixel column.
    pub x_ticks: Vec<Vec<(f64, i32)>>,
}

/// A figure and its layout.
pub struct Figure {
    pub image: Image,
    pub layout: Layout,
}

/// An 8-bit RGB raster that plotters draws into.
pub struct Canvas {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Canvas {
    /// A white canvas.
    pub fn new(width: u32, height: u32) -> Self {
        Canvas {
            width,
            height,
            rgb: vec![255; width as usize * height as usize * 3],
        }
    }

    /// A canvas holding `image` (gray images in each channel), values clamped to [0, 1].
    pub fn from_image(image: &Image) -> Self {
        let mut rgb = Vec::with_capacity(image.width * image.height * 3);
        for i in 0..image.width * image.height {
            for c in 0..3 {
                let v = image.channels[c.min(image.channels.len() - 1)][i];
                rgb.push((v.clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
        Canvas {
            width: image.width as u32,
            height: image.height as u32,
            rgb,
        }
    }

    pub fn area(&mut self) -> Area<'_> {
        BitMapBackend::with_buffer(&mut self.rgb, (self.width, self.height)).into_drawing_area()
    }

    /// The canvas as an 8-bit RGB image for the shared image writer.
    pub fn into_image(self) -> Image {
        let plane = |k: usize| {
            self.rgb
                .iter()
                .skip(k)
                .step_by(3)
                .map(|&v| f32::from(v) / 255.0)
                .collect()
        };
        Image::new(
            self.width as usize,
            self.height as usize,
            vec![plane(0), plane(1), plane(2)],
            SampleDepth::U8,
        )
    }
}

/// The box `text` of `size` covers when drawn with its top-left anchor at `at` (the renderer
/// puts cap tops a little above the anchor and descenders below its nominal height).
pub fn text_box(area: &Area, text: &str, size: f64, at: (i32, i32)) -> Result<Rect> {
    let (w, _) = area
        .estimate_text_size(text, &font(size))
        .map_err(failed("text"))?;
    let top = (0.15 * size).ceil() as i32;
    let bottom = (0.75 * size).ceil() as i32;
    Ok(Rect {
        x0: at.0 - 1,
        y0: at.1 - top,
        x1: at.0 + w as i32 + 1,
        y1: at.1 + bottom,
    })
}

/// Draws `text` with its top-left anchor at `at`; returns its box.
pub fn text(area: &Area, text: &str, size: f64, colour: &RGBColor, at: (i32, i32)) -> Result<Rect> {
    area.draw(&Text::new(text.to_string(), at, font(size).color(colour)))
        .map_err(failed("text"))?;
    text_box(area, text, size, at)
}

/// How a legend entry or a data point is marked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    Line,
    Cross,
    Circle,
    Diamond,
}

/// Draws `mark` centred at `p`, `r` pixels from its centre to its edge.
pub fn mark(area: &Area, mark: Mark, p: (i32, i32), r: i32, colour: &RGBColor) -> Result<()> {
    let (x, y) = p;
    let stroke = colour.stroke_width(2);
    let drawn = match mark {
        Mark::Line => area.draw(&PathElement::new(
            vec![(x - 2 * r, y), (x + 2 * r, y)],
            stroke,
        )),
        Mark::Cross => area
            .draw(&PathElement::new(
                vec![(x - r, y - r), (x + r, y + r)],
                stroke,
            ))
            .and_then(|_| {
                area.draw(&PathElement::new(
                    vec![(x - r, y + r), (x + r, y - r)],
                    stroke,
                ))
            }),
        Mark::Circle => area
            .draw(&Circle::new(p, r, colour.filled()))
            .and_then(|_| area.draw(&Circle::new(p, r, INK.stroke_width(1)))),
        Mark::Diamond => area
            .draw(&Polygon::new(
                vec![
                    (x, y - r - 1),
                    (x + r + 1, y),
                    (x, y + r + 1),
                    (x - r - 1, y),
                ],
                colour.filled(),
            ))
            .and_then(|_| {
                area.draw(&PathElement::new(
                    vec![
                        (x, y - r - 1),
                        (x + r + 1, y),
                        (x, y + r + 1),
                        (x - r - 1, y),
                        (x, y - r - 1),
                    ],
                    INK.stroke_width(1),
                ))
            }),
    };
    drawn.map_err(failed("marker"))
}

/// One line of a legend.
pub struct Entry {
    pub label: String,
    pub colour: RGBColor,
    pub mark: Mark,
}

/// A framed legend with its top-left corner at `at`, `title` on top; returns its box (the
/// caller places it outside every plotting area). Its texts go into `layout`.
pub fn legend(
    area: &Area,
    at: (i32, i32),
    title: &str,
    entries: &[Entry],
    layout: &mut Layout,
) -> Result<Rect> {
    const SIZE: f64 = 15.0;
    const ROW: i32 = 24;
    let mut width = text_box(area, title, SIZE, (0, 0))?.x1;
    for e in entries {
        width = width.max(44 + text_box(area, &e.label, SIZE, (0, 0))?.x1);
    }
    let rect = Rect::new(
        at.0,
        at.1,
        width + 20,
        ROW * (entries.len() as i32 + 1) + 12,
    );
    area.draw(&Rectangle::new(
        [(rect.x0, rect.y0), (rect.x1, rect.y1)],
        WHITE.filled(),
    ))
    .and_then(|_| {
        area.draw(&Rectangle::new(
            [(rect.x0, rect.y0), (rect.x1, rect.y1)],
            GRAY.stroke_width(1),
        ))
    })
    .map_err(failed("legend"))?;
    let b = text(area, title, SIZE, &INK, (at.0 + 10, at.1 + 10))?;
    layout.texts.push((title.into(), b));
    for (i, e) in entries.iter().enumerate() {
        let y = at.1 + 10 + ROW * (i as i32 + 1);
        mark(area, e.mark, (at.0 + 24, y + 6), 5, &e.colour)?;
        let b = text(area, &e.label, SIZE, &INK, (at.0 + 46, y))?;
        layout.texts.push((e.label.clone(), b));
    }
    layout.legends.push(rect);
    Ok(rect)
}

/// Labels the point `p` with `label`: the first place around it (nearest first) whose box stays
/// inside `bounds` and clear of `taken`, joined to the point by a leader line when it is not
/// right beside it; the box is added to `taken` and returned.
pub fn label_point(
    area: &Area,
    p: (i32, i32),
    label: &str,
    size: f64,
    bounds: Rect,
    taken: &mut Vec<Rect>,
) -> Result<Rect> {
    let probe = text_box(area, label, size, (0, 0))?;
    let (w, h) = (probe.x1 - probe.x0, probe.y1 - probe.y0);
    let top = -probe.y0;
    let mut choice = None;
    'search: for d in [8, 18, 30, 44, 60, 80, 105, 135] {
        // Right, left, above, below, then the diagonals.
        for (dx, dy) in [
            (d, -h / 2),
            (-d - w, -h / 2),
            (-w / 2, -d - h),
            (-w / 2, d),
            (d, -d - h),
            (d, d),
            (-d - w, -d - h),
            (-d - w, d),
        ] {
            let b = Rect::new(p.0 + dx, p.1 + dy, w, h);
            if b.inside(&bounds) && !taken.iter().any(|t| t.overlaps(&b)) {
                choice = Some((b, d));
                break 'search;
            }
        }
    }
    let (b, d) = choice.unwrap_or((Rect::new(p.0 + 8, p.1 - h / 2, w, h), 8));
    if d > 8 {
        let to = (p.0.clamp(b.x0, b.x1 - 1), (p.1).clamp(b.y0, b.y1 - 1));
        area.draw(&PathElement::new(vec![p, to], GRAY.stroke_width(1)))
            .map_err(failed("label"))?;
    }
    let drawn = text(area, label, size, &INK, (b.x0 + 1, b.y0 + top))?;
    taken.push(drawn);
    Ok(drawn)
}

/// Tick values at 1, 2 and 5 times each power of ten inside `[lo, hi]` (`lo > 0`), for a log
/// axis.
pub fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let mut out = Vec::new();
    let mut decade = 10f64.powf(lo.log10().floor());
    while decade <= hi {
        for m in [1.0, 2.0, 5.0] {
            let v = m * decade;
            if v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9) {
                out.push(v);
            }
        }
        decade *= 10.0;
    }
    out
}

/// A number as a tick label: no trailing zeros, at most three decimals.
pub fn number(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Pixels in `r` of `image` darker than `below` (0-1) in every channel.
    pub(crate) fn dark_pixels(image: &Image, r: &Rect, below: f32) -> usize {
        let mut n = 0;
        for y in r.y0.max(0)..r.y1.min(image.height as i32) {
            for x in r.x0.max(0)..r.x1.min(image.width as i32) {
                let i = y as usize * image.width + x as usize;
                if image.channels.iter().all(|c| c[i] < below) {
                    n += 1;
                }
            }
        }
        n
    }

    #[test]
    fn ticks_are_one_two_five_per_decade_and_numbers_are_short() {
        assert_eq!(log_ticks(0.3, 12.0), vec![0.5, 1.0, 2.0, 5.0, 10.0]);
        assert_eq!(log_ticks(1.0, 1.0), vec![1.0]);
        assert_eq!(number(0.5), "0.5");
        assert_eq!(number(-0.0), "0");
        assert_eq!(number(20.0), "20");
    }

    #[test]
    fn text_in_the_embedded_font_marks_its_box_and_only_its_box() {
        let mut canvas = Canvas::new(200, 60);
        let b = {
            let area = canvas.area();
            text(&area, "µm, s: 0.5", 20.0, &INK, (10, 20)).unwrap()
        };
        let image = canvas.into_image();
        assert!(dark_pixels(&image, &b, 0.5) > 40, "{b:?}");
        let whole = Rect::new(0, 0, 200, 60);
        assert_eq!(
            dark_pixels(&image, &whole, 0.5),
            dark_pixels(&image, &b, 0.5),
            "ink outside the text's box {b:?}"
        );
    }

    #[test]
    fn labels_placed_around_one_point_do_not_overlap() {
        let mut canvas = Canvas::new(300, 200);
        let area = canvas.area();
        let bounds = Rect::new(0, 0, 300, 200);
        let mut taken = vec![Rect::new(140, 90, 20, 20)];
        let mut boxes = Vec::new();
        for name in ["fast", "balanced", "best", "every pixel + RL"] {
            boxes.push(label_point(&area, (150, 100), name, 14.0, bounds, &mut taken).unwrap());
        }
        for (i, a) in boxes.iter().enumerate() {
            assert!(a.inside(&bounds) && !a.overlaps(&taken[0]), "{a:?}");
            for b in &boxes[i + 1..] {
                assert!(!a.overlaps(b), "{a:?} {b:?}");
            }
        }
    }
}
