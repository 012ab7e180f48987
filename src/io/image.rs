//! Images in and out: PNG (8/16-bit, via the `image` crate) and TIFF (8/16-bit integer and
//! 32-bit float, via the `tiff` crate, which also covers gray float), gray or RGB (alpha is
//! dropped). Integer samples are scaled to [0, 1]; float samples are kept as they are. Sizes are
//! checked from the header before any pixel is decoded (decompression bombs).

use std::io::Cursor;

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Sample type of a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SampleDepth {
    U8,
    U16,
    F32,
}

/// A planar image: one `width * height` plane per channel (1 gray, 3 RGB), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: Vec<Vec<f32>>,
    /// Depth of the file it came from (the default output depth).
    pub depth: SampleDepth,
}

/// Limits checked from the header before decoding.
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    pub max_pixels: u64,
    pub max_side: u32,
}

impl Default for ImageLimits {
    fn default() -> Self {
        ImageLimits {
            max_pixels: 64_000_000,
            max_side: 32_768,
        }
    }
}

impl Image {
    /// A gray image from one plane.
    pub fn gray(width: usize, height: usize, plane: Vec<f32>, depth: SampleDepth) -> Self {
        assert_eq!(plane.len(), width * height);
        Image {
            width,
            height,
            channels: vec![plane],
            depth,
        }
    }

    /// Mean over channels (for overlays and plots).
    pub fn luminance(&self) -> Vec<f32> {
        let n = self.channels.len() as f32;
        (0..self.width * self.height)
            .map(|i| self.channels.iter().map(|c| c[i]).sum::<f32>() / n)
            .collect()
    }
}

fn img_err(name: &str, message: impl Into<String>) -> Error {
    Error::Image {
        source_name: name.to_string(),
        message: message.into(),
    }
}

fn check_size(name: &str, w: u32, h: u32, limits: &ImageLimits) -> Result<()> {
    if w == 0 || h == 0 {
        return Err(img_err(name, format!("empty image ({w} x {h})")));
    }
    if w > limits.max_side || h > limits.max_side || (w as u64) * (h as u64) > limits.max_pixels {
        return Err(img_err(
            name,
            format!(
                "{w} x {h} pixels exceeds the limit ({} pixels, {} per side)",
                limits.max_pixels, limits.max_side
            ),
        ));
    }
    Ok(())
}

/// Reads a PNG or TIFF from bytes (the format is recognised by its signature).
pub fn decode_image(bytes: &[u8], name: &str, limits: &ImageLimits) -> Result<Image> {
    if bytes.starts_with(b"\x89PNG") {
        decode_png(bytes, name, limits)
    } else if bytes.starts_with(b"II*\0") || bytes.starts_with(b"MM\0*") {
        decode_tiff(bytes, name, limits)
    } else {
        Err(img_err(name, "not a PNG or TIFF file"))
    }
}

/// Reads an image file.
pub fn read_image(path: &std::path::Path, limits: &ImageLimits) -> Result<Image> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| Error::io(format!("reading {name}"), e))?;
    decode_image(&bytes, &name, limits)
}

fn planes_from<T: Copy>(
    data: &[T],
    channels_in: usize,
    keep: usize,
    conv: impl Fn(T) -> f32,
) -> Vec<Vec<f32>> {
    (0..keep)
        .map(|c| {
            data.iter()
                .skip(c)
                .step_by(channels_in)
                .map(|&v| conv(v))
                .collect()
        })
        .collect()
}

fn decode_png(bytes: &[u8], name: &str, limits: &ImageLimits) -> Result<Image> {
    use image::{DynamicImage, ImageDecoder};
    let decoder = image::codecs::png::PngDecoder::new(Cursor::new(bytes))
        .map_err(|e| img_err(name, format!("corrupt PNG: {e}")))?;
    let (w, h) = decoder.dimensions();
    check_size(name, w, h, limits)?;
    let dynamic = DynamicImage::from_decoder(decoder)
        .map_err(|e| img_err(name, format!("corrupt PNG: {e}")))?;
    let (width, height) = (w as usize, h as usize);
    let to8 = |v: u8| v as f32 / 255.0;
    let to16 = |v: u16| v as f32 / 65535.0;
    let (channels, depth) = match dynamic {
        DynamicImage::ImageLuma8(b) => (planes_from(b.as_raw(), 1, 1, to8), SampleDepth::U8),
        DynamicImage::ImageLumaA8(b) => (planes_from(b.as_raw(), 2, 1, to8), SampleDepth::U8),
        DynamicImage::ImageRgb8(b) => (planes_from(b.as_raw(), 3, 3, to8), SampleDepth::U8),
        DynamicImage::ImageRgba8(b) => (planes_from(b.as_raw(), 4, 3, to8), SampleDepth::U8),
        DynamicImage::ImageLuma16(b) => (planes_from(b.as_raw(), 1, 1, to16), SampleDepth::U16),
        DynamicImage::ImageLumaA16(b) => (planes_from(b.as_raw(), 2, 1, to16), SampleDepth::U16),
        DynamicImage::ImageRgb16(b) => (planes_from(b.as_raw(), 3, 3, to16), SampleDepth::U16),
        DynamicImage::ImageRgba16(b) => (planes_from(b.as_raw(), 4, 3, to16), SampleDepth::U16),
        other => (
            planes_from(other.to_rgb32f().as_raw(), 3, 3, |v| v),
            SampleDepth::F32,
        ),
    };
    Ok(Image {
        width,
        height,
        channels,
        depth,
    })
}

fn decode_tiff(bytes: &[u8], name: &str, limits: &ImageLimits) -> Result<Image> {
    use tiff::decoder::{Decoder, DecodingResult};
    use tiff::ColorType;
    let bad = |e: tiff::TiffError| img_err(name, format!("corrupt or unsupported TIFF: {e}"));
    let mut decoder = Decoder::new(Cursor::new(bytes)).map_err(bad)?;
    let (w, h) = decoder.dimensions().map_err(bad)?;
    check_size(name, w, h, limits)?;
    let mut tiff_limits = tiff::decoder::Limits::default();
    tiff_limits.decoding_buffer_size = (limits.max_pixels as usize).saturating_mul(16);
    let mut decoder = decoder.with_limits(tiff_limits);
    let (channels_in, keep) = match decoder.colortype().map_err(bad)? {
        ColorType::Gray(_) => (1, 1),
        ColorType::GrayA(_) => (2, 1),
        ColorType::RGB(_) => (3, 3),
        ColorType::RGBA(_) => (4, 3),
        other => {
            return Err(img_err(
                name,
                format!("unsupported TIFF colour type {other:?} (gray or RGB only)"),
            ))
        }
    };
    let (channels, depth) = match decoder.read_image().map_err(bad)? {
        DecodingResult::U8(d) => (
            planes_from(&d, channels_in, keep, |v| v as f32 / 255.0),
            SampleDepth::U8,
        ),
        DecodingResult::U16(d) => (
            planes_from(&d, channels_in, keep, |v| v as f32 / 65535.0),
            SampleDepth::U16,
        ),
        DecodingResult::F32(d) => (planes_from(&d, channels_in, keep, |v| v), SampleDepth::F32),
        DecodingResult::F64(d) => (
            planes_from(&d, channels_in, keep, |v| v as f32),
            SampleDepth::F32,
        ),
        _ => {
            return Err(img_err(
                name,
                "unsupported TIFF sample type (8/16-bit unsigned or 32/64-bit float only)",
            ))
        }
    };
    let image = Image {
        width: w as usize,
        height: h as usize,
        channels,
        depth,
    };
    if let Some((c, i)) = first_non_finite(&image) {
        return Err(img_err(
            name,
            format!(
                "non-finite value at pixel (x {}, y {}) of channel {c}",
                i % image.width,
                i / image.width
            ),
        ));
    }
    Ok(image)
}

/// First NaN or infinite sample: (channel, index).
fn first_non_finite(image: &Image) -> Option<(usize, usize)> {
    image
        .channels
        .iter()
        .enumerate()
        .find_map(|(c, p)| p.iter().position(|v| !v.is_finite()).map(|i| (c, i)))
}

/// What a file holds, found by decoding it piece by piece.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageInfo {
    pub width: usize,
    pub height: usize,
    /// Colour channels kept (1 gray, 3 RGB; alpha is dropped).
    pub channels: usize,
    pub depth: SampleDepth,
}

/// Checks a PNG or TIFF completely (header limits, every row or strip decodes, float samples
/// finite) while holding only one row or strip in memory, so a large upload can be validated
/// without the memory of its decoded pixels. Errors are those [`decode_image`] would give.
pub fn inspect_image<R: std::io::Read + std::io::Seek>(
    mut reader: R,
    name: &str,
    limits: &ImageLimits,
) -> Result<ImageInfo> {
    use std::io::SeekFrom;
    let mut magic = [0u8; 4];
    let read_err = |e: std::io::Error| Error::io(format!("reading {name}"), e);
    let got = reader.read(&mut magic).map_err(read_err)?;
    reader.seek(SeekFrom::Start(0)).map_err(read_err)?;
    let magic = &magic[..got];
    if magic.starts_with(b"\x89PNG") {
        inspect_png(std::io::BufReader::new(reader), name, limits)
    } else if magic.starts_with(b"II*\0") || magic.starts_with(b"MM\0*") {
        inspect_tiff(reader, name, limits)
    } else {
        Err(img_err(name, "not a PNG or TIFF file"))
    }
}

fn inspect_png<R: std::io::BufRead + std::io::Seek>(
    reader: R,
    name: &str,
    limits: &ImageLimits,
) -> Result<ImageInfo> {
    let bad = |e: png::DecodingError| img_err(name, format!("corrupt PNG: {e}"));
    let mut decoder = png::Decoder::new(reader);
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(bad)?;
    let info = reader.info();
    check_size(name, info.width, info.height, limits)?;
    let (width, height) = (info.width as usize, info.height as usize);
    let depth = match info.bit_depth {
        png::BitDepth::Sixteen => SampleDepth::U16,
        _ => SampleDepth::U8,
    };
    let channels = match info.color_type {
        png::ColorType::Grayscale | png::ColorType::GrayscaleAlpha => 1,
        _ => 3,
    };
    let mut rows = 0;
    while reader.next_row().map_err(bad)?.is_some() {
        rows += 1;
    }
    if rows < height {
        return Err(img_err(
            name,
            format!("corrupt PNG: {rows} of {height} rows"),
        ));
    }
    Ok(ImageInfo {
        width,
        height,
        channels,
        depth,
    })
}

fn inspect_tiff<R: std::io::Read + std::io::Seek>(
    reader: R,
    name: &str,
    limits: &ImageLimits,
) -> Result<ImageInfo> {
    use tiff::decoder::{ChunkType, Decoder, DecodingResult};
    use tiff::ColorType;
    let bad = |e: tiff::TiffError| img_err(name, format!("corrupt or unsupported TIFF: {e}"));
    let mut decoder = Decoder::new(reader).map_err(bad)?;
    let (w, h) = decoder.dimensions().map_err(bad)?;
    check_size(name, w, h, limits)?;
    let channels = match decoder.colortype().map_err(bad)? {
        ColorType::Gray(_) | ColorType::GrayA(_) => 1,
        ColorType::RGB(_) | ColorType::RGBA(_) => 3,
        other => {
            return Err(img_err(
                name,
                format!("unsupported TIFF colour type {other:?} (gray or RGB only)"),
            ))
        }
    };
    let chunks = match decoder.get_chunk_type() {
        ChunkType::Strip => decoder.strip_count(),
        ChunkType::Tile => decoder.tile_count(),
    }
    .map_err(bad)?;
    let mut depth = SampleDepth::U8;
    for i in 0..chunks {
        depth = match decoder.read_chunk(i).map_err(bad)? {
            DecodingResult::U8(_) => SampleDepth::U8,
            DecodingResult::U16(_) => SampleDepth::U16,
            DecodingResult::F32(d) if d.iter().all(|v| v.is_finite()) => SampleDepth::F32,
            DecodingResult::F64(d) if d.iter().all(|v| v.is_finite()) => SampleDepth::F32,
            DecodingResult::F32(_) | DecodingResult::F64(_) => {
                return Err(img_err(
                    name,
                    format!("non-finite value in strip or tile {i}"),
                ))
            }
            _ => {
                return Err(img_err(
                    name,
                    "unsupported TIFF sample type (8/16-bit unsigned or 32/64-bit float only)",
                ))
            }
        };
    }
    Ok(ImageInfo {
        width: w as usize,
        height: h as usize,
        channels,
        depth,
    })
}

/// Whether a path names a TIFF file (by extension); anything else is written as PNG.
fn is_tiff(path: &std::path::Path) -> bool {
    matches!(
        path.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("tif" | "tiff")
    )
}

/// Encodes `image` at `depth`; integer depths clip to [0, 1] and return how many samples were
/// clipped, so no clipping goes unreported. PNG cannot hold floats: F32 needs a TIFF path.
pub fn write_image(image: &Image, path: &std::path::Path, depth: SampleDepth) -> Result<usize> {
    let name = path.display().to_string();
    let bytes = encode_image(image, is_tiff(path), depth, &name)?;
    std::fs::write(path, bytes.1).map_err(|e| Error::io(format!("writing {name}"), e))?;
    Ok(bytes.0)
}

/// Interleaves and encodes; returns (clipped samples, file bytes).
pub fn encode_image(
    image: &Image,
    tiff: bool,
    depth: SampleDepth,
    name: &str,
) -> Result<(usize, Vec<u8>)> {
    let nch = image.channels.len();
    if nch != 1 && nch != 3 {
        return Err(img_err(
            name,
            format!("{nch} channels: only gray or RGB can be written"),
        ));
    }
    let n = image.width * image.height;
    let mut clipped = 0usize;
    let mut interleaved_f = Vec::with_capacity(n * nch);
    for i in 0..n {
        for c in &image.channels {
            interleaved_f.push(c[i]);
        }
    }
    let mut quantise = |max: f32| -> Vec<u32> {
        interleaved_f
            .iter()
            .map(|&v| {
                if !(0.0..=1.0).contains(&v) {
                    clipped += 1;
                }
                let v = if v.is_finite() {
                    v.clamp(0.0, 1.0)
                } else {
                    0.0
                };
                (v * max).round() as u32
            })
            .collect()
    };
    let (w, h) = (image.width as u32, image.height as u32);
    let mut out = Cursor::new(Vec::new());
    let enc_err = |e: String| img_err(name, format!("encoding failed: {e}"));
    if tiff {
        use tiff::encoder::{colortype, TiffEncoder};
        let mut enc = TiffEncoder::new(&mut out).map_err(|e| enc_err(e.to_string()))?;
        let r = match (depth, nch) {
            (SampleDepth::U8, 1) => enc.write_image::<colortype::Gray8>(
                w,
                h,
                &quantise(255.0).iter().map(|&v| v as u8).collect::<Vec<_>>(),
            ),
            (SampleDepth::U8, _) => enc.write_image::<colortype::RGB8>(
                w,
                h,
                &quantise(255.0).iter().map(|&v| v as u8).collect::<Vec<_>>(),
            ),
            (SampleDepth::U16, 1) => enc.write_image::<colortype::Gray16>(
                w,
                h,
                &quantise(65535.0)
                    .iter()
                    .map(|&v| v as u16)
                    .collect::<Vec<_>>(),
            ),
            (SampleDepth::U16, _) => enc.write_image::<colortype::RGB16>(
                w,
                h,
                &quantise(65535.0)
                    .iter()
                    .map(|&v| v as u16)
                    .collect::<Vec<_>>(),
            ),
            (SampleDepth::F32, 1) => {
                enc.write_image::<colortype::Gray32Float>(w, h, &interleaved_f)
            }
            (SampleDepth::F32, _) => enc.write_image::<colortype::RGB32Float>(w, h, &interleaved_f),
        };
        r.map_err(|e| enc_err(e.to_string()))?;
    } else {
        use image::{ExtendedColorType, ImageEncoder};
        let enc = image::codecs::png::PngEncoder::new(&mut out);
        let color = |gray, rgb| if nch == 1 { gray } else { rgb };
        let r = match depth {
            SampleDepth::U8 => {
                let data: Vec<u8> = quantise(255.0).iter().map(|&v| v as u8).collect();
                enc.write_image(
                    &data,
                    w,
                    h,
                    color(ExtendedColorType::L8, ExtendedColorType::Rgb8),
                )
            }
            SampleDepth::U16 => {
                let data: Vec<u8> = quantise(65535.0)
                    .iter()
                    .flat_map(|&v| (v as u16).to_ne_bytes())
                    .collect();
                enc.write_image(
                    &data,
                    w,
                    h,
                    color(ExtendedColorType::L16, ExtendedColorType::Rgb16),
                )
            }
            SampleDepth::F32 => {
                return Err(img_err(
                    name,
                    "PNG cannot hold 32-bit float samples: write a .tif",
                ))
            }
        };
        r.map_err(|e| enc_err(e.to_string()))?;
    }
    Ok((clipped, out.into_inner()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(nch: usize, depth: SampleDepth) -> Image {
        let (w, h) = (7, 5);
        let channels = (0..nch)
            .map(|c| {
                (0..w * h)
                    .map(|i| ((i * (c + 1)) % 35) as f32 / 34.0)
                    .collect()
            })
            .collect();
        Image {
            width: w,
            height: h,
            channels,
            depth,
        }
    }

    #[test]
    fn every_format_and_depth_round_trips() {
        for nch in [1, 3] {
            for (tiff, depth, tol) in [
                (false, SampleDepth::U8, 0.5 / 255.0),
                (false, SampleDepth::U16, 0.5 / 65535.0),
                (true, SampleDepth::U8, 0.5 / 255.0),
                (true, SampleDepth::U16, 0.5 / 65535.0),
                (true, SampleDepth::F32, 0.0),
            ] {
                let img = ramp(nch, depth);
                let (clipped, bytes) = encode_image(&img, tiff, depth, "t").unwrap();
                assert_eq!(clipped, 0);
                let back = decode_image(&bytes, "t", &ImageLimits::default()).unwrap();
                assert_eq!((back.width, back.height, back.depth), (7, 5, depth));
                assert_eq!(back.channels.len(), nch);
                for (a, b) in img.channels.iter().zip(&back.channels) {
                    for (x, y) in a.iter().zip(b) {
                        assert!((x - y).abs() <= tol + 1e-7, "{tiff} {depth:?}: {x} vs {y}");
                    }
                }
            }
        }
    }

    #[test]
    fn out_of_range_samples_are_clipped_and_counted() {
        // Two samples below 0, one above 1, one non-finite, in both channels' worth of RGB.
        let values = [-0.2f32, 0.5, 1.3, f32::NAN, 0.25, -1e-3];
        for nch in [1, 3] {
            let img = Image {
                width: 3,
                height: 2,
                channels: vec![values.to_vec(); nch],
                depth: SampleDepth::U16,
            };
            for (tiff, depth) in [
                (false, SampleDepth::U8),
                (false, SampleDepth::U16),
                (true, SampleDepth::U16),
            ] {
                let (clipped, bytes) = encode_image(&img, tiff, depth, "t").unwrap();
                assert_eq!(clipped, 4 * nch, "{tiff} {depth:?}");
                let back = decode_image(&bytes, "t", &ImageLimits::default()).unwrap();
                let expected = [0.0, 0.5, 1.0, 0.0, 0.25, 0.0];
                for (x, y) in back.channels[nch - 1].iter().zip(expected) {
                    assert!((x - y).abs() < 3e-3, "{tiff} {depth:?}: {x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn inspection_agrees_with_decoding_and_finds_the_same_faults() {
        let limits = ImageLimits::default();
        for (nch, tiff, depth) in [
            (1, false, SampleDepth::U16),
            (3, false, SampleDepth::U8),
            (1, true, SampleDepth::F32),
            (3, true, SampleDepth::U16),
        ] {
            let (_, bytes) = encode_image(&ramp(nch, depth), tiff, depth, "t").unwrap();
            let info = inspect_image(Cursor::new(&bytes), "t", &limits).unwrap();
            let full = decode_image(&bytes, "t", &limits).unwrap();
            assert_eq!(
                info,
                ImageInfo {
                    width: full.width,
                    height: full.height,
                    channels: full.channels.len(),
                    depth: full.depth
                }
            );
            let truncated = &bytes[..bytes.len() * 2 / 3];
            assert!(
                inspect_image(Cursor::new(truncated), "t", &limits).is_err(),
                "{tiff} {depth:?}"
            );
        }
        let mut nan = ramp(1, SampleDepth::F32);
        nan.channels[0][3] = f32::INFINITY;
        let (_, bytes) = encode_image(&nan, true, SampleDepth::F32, "t").unwrap();
        let msg = inspect_image(Cursor::new(&bytes), "n.tif", &limits)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("n.tif") && msg.contains("non-finite"), "{msg}");
        let (_, bytes) =
            encode_image(&ramp(1, SampleDepth::U8), false, SampleDepth::U8, "t").unwrap();
        let tiny = ImageLimits {
            max_pixels: 10,
            max_side: 100,
        };
        assert!(inspect_image(Cursor::new(&bytes), "t", &tiny)
            .unwrap_err()
            .to_string()
            .contains("exceeds"));
    }

    #[test]
    fn limits_are_checked_before_decoding_and_clipping_is_counted() {
        let img = ramp(1, SampleDepth::U8);
        let (_, bytes) = encode_image(&img, false, SampleDepth::U8, "t").unwrap();
        let tiny = ImageLimits {
            max_pixels: 10,
            max_side: 100,
        };
        let msg = decode_image(&bytes, "up.png", &tiny)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("up.png") && msg.contains("exceeds"), "{msg}");
        let msg = decode_image(b"GIF89a....", "x.gif", &ImageLimits::default())
            .unwrap_err()
            .to_string();
        assert!(msg.contains("not a PNG or TIFF"), "{msg}");
        let mut hot = img.clone();
        hot.channels[0][3] = 1.5;
        hot.channels[0][4] = -0.2;
        assert_eq!(
            encode_image(&hot, false, SampleDepth::U8, "t").unwrap().0,
            2
        );
        let mut nan = img;
        nan.channels[0][8] = f32::NAN;
        let (_, bytes) = encode_image(&nan, true, SampleDepth::F32, "t").unwrap();
        let msg = decode_image(&bytes, "n.tif", &ImageLimits::default())
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("non-finite") && msg.contains("x 1, y 1"),
            "{msg}"
        );
    }
}
