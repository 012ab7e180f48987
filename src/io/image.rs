//! Images in and out: PNG (via the `png` crate) and TIFF (via the `tiff` crate) as other tools
//! write them. Read: TIFF planar or chunky, striped or tiled, uncompressed, LZW, Deflate or
//! PackBits, little- or big-endian, classic or BigTIFF; PNG of any bit depth and colour type
//! (palettes and low bit depths expanded); 8/16-bit unsigned integer or 32/64-bit float samples;
//! gray, gray+alpha, RGB or RGBA (alpha and other extra samples are dropped with a warning that
//! reaches the report). Integer samples are scaled to [0, 1]; float samples are kept as they
//! are. Written: gray or RGB, 8/16-bit PNG or TIFF, 32-bit float TIFF. Every failure names the
//! file and what is unsupported. Sizes are checked from the header before any pixel is decoded
//! (decompression bombs).
//!
//! Each image carries its file's [`Metadata`] (georeferencing, EXIF, XMP, ICC, text; see
//! `io::metadata`): the readers fill it and the writers write it, so whatever copies an
//! [`Image`] (a restoration, a blur) keeps it.

use std::io::Cursor;

use serde::{Deserialize, Serialize};

pub use super::metadata::Metadata;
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
    /// The file's metadata (empty for an image made here), written with the image.
    pub metadata: Metadata,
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
        Image::new(width, height, vec![plane], depth)
    }

    /// An image made here, without metadata.
    pub fn new(width: usize, height: usize, channels: Vec<Vec<f32>>, depth: SampleDepth) -> Self {
        Image {
            width,
            height,
            channels,
            depth,
            metadata: Metadata::default(),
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
    } else if is_tiff_signature(bytes) {
        decode_tiff(bytes, name, limits)
    } else {
        Err(img_err(name, "not a PNG or TIFF file"))
    }
}

/// Classic (`II*\0`, `MM\0*`) or BigTIFF (`II+\0`, `MM\0+`).
fn is_tiff_signature(bytes: &[u8]) -> bool {
    [b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"]
        .iter()
        .any(|m| bytes.starts_with(*m))
}

/// Reads an image file.
pub fn read_image(path: &std::path::Path, limits: &ImageLimits) -> Result<Image> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| Error::io(format!("reading {name}"), e))?;
    decode_image(&bytes, &name, limits)
}

/// The warning for samples beyond the colour channels.
fn dropped_warning(name: &str, what: &str, kept: usize) -> String {
    format!(
        "image {name}: {what} dropped; the {} restored",
        if kept == 1 {
            "gray channel is"
        } else {
            "three colour channels are"
        }
    )
}

// ---------------------------------------------------------------------------------------------
// PNG

fn png_setup<R: std::io::BufRead + std::io::Seek>(
    reader: R,
    name: &str,
    limits: &ImageLimits,
) -> Result<png::Reader<R>> {
    let bad = |e: png::DecodingError| img_err(name, format!("corrupt PNG: {e}"));
    let mut decoder = png::Decoder::new(reader);
    decoder.set_transformations(png::Transformations::EXPAND);
    let reader = decoder.read_info().map_err(bad)?;
    let info = reader.info();
    check_size(name, info.width, info.height, limits)?;
    Ok(reader)
}

/// Colour channels in a PNG's output colour type, and those kept.
fn png_channels(color: png::ColorType) -> (usize, usize) {
    match color {
        png::ColorType::Grayscale => (1, 1),
        png::ColorType::GrayscaleAlpha => (2, 1),
        png::ColorType::Rgb | png::ColorType::Indexed => (3, 3),
        png::ColorType::Rgba => (4, 3),
    }
}

fn decode_png(bytes: &[u8], name: &str, limits: &ImageLimits) -> Result<Image> {
    let bad = |e: png::DecodingError| img_err(name, format!("corrupt PNG: {e}"));
    let mut reader = png_setup(Cursor::new(bytes), name, limits)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| img_err(name, "the decoded image does not fit in memory"))?;
    let mut buf = vec![0u8; size];
    let out = reader.next_frame(&mut buf).map_err(bad)?;
    reader.finish().map_err(bad)?;
    let (width, height) = (out.width as usize, out.height as usize);
    let (channels_in, keep) = png_channels(out.color_type);
    let n = width * height;
    let (channels, depth) = match out.bit_depth {
        png::BitDepth::Sixteen => {
            let v: Vec<u16> = buf[..n * channels_in * 2]
                .chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect();
            (
                planes_chunky(&v, channels_in, keep, |x| x as f32 / 65535.0),
                SampleDepth::U16,
            )
        }
        _ => (
            planes_chunky(&buf[..n * channels_in], channels_in, keep, |x| {
                x as f32 / 255.0
            }),
            SampleDepth::U8,
        ),
    };
    let mut metadata = super::metadata::read_png(reader.info());
    if channels_in > keep {
        let what = if reader.info().trns.is_some() {
            "transparency (tRNS)"
        } else {
            "the alpha channel"
        };
        metadata.warnings.push(dropped_warning(name, what, keep));
    }
    Ok(Image {
        width,
        height,
        channels,
        depth,
        metadata,
    })
}

fn planes_chunky<T: Copy>(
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

// ---------------------------------------------------------------------------------------------
// TIFF

/// How a TIFF stores its samples, checked before decoding.
#[derive(Debug, Clone)]
struct TiffLayout {
    samples_per_pixel: usize,
    /// Colour channels kept (1 gray, 3 RGB).
    keep: usize,
    planar: bool,
    depth: SampleDepth,
    /// What is dropped (alpha, extra samples), for the warning.
    dropped: Option<String>,
    /// How the samples are read when the file does not say (for the report).
    note: Option<String>,
}

fn photometric_name(p: u16) -> String {
    match p {
        0 => "WhiteIsZero".into(),
        1 => "BlackIsZero".into(),
        2 => "RGB".into(),
        3 => "Palette".into(),
        4 => "TransparencyMask".into(),
        5 => "CMYK".into(),
        6 => "YCbCr".into(),
        8 => "CIELab".into(),
        9 => "ICCLab".into(),
        10 => "ITULab".into(),
        32844 => "LogL".into(),
        32845 => "LogLuv".into(),
        other => format!("{other}"),
    }
}

/// Reads and checks the layout fields of the current TIFF image.
fn tiff_layout<R: std::io::Read + std::io::Seek>(
    decoder: &mut tiff::decoder::Decoder<R>,
    name: &str,
) -> Result<TiffLayout> {
    use tiff::tags::Tag;
    let bad = |e: tiff::TiffError| img_err(name, format!("corrupt or unsupported TIFF: {e}"));
    let unsupported = |what: String| {
        img_err(
            name,
            format!("{what} is not supported (gray or RGB, with or without alpha: 8/16-bit unsigned integer or 32/64-bit float samples)"),
        )
    };
    let mut ifd = decoder.image_ifd();
    let spp = ifd
        .find_tag_unsigned::<u16>(Tag::SamplesPerPixel)
        .map_err(bad)?
        .unwrap_or(1) as usize;
    let photometric = ifd
        .find_tag_unsigned::<u16>(Tag::PhotometricInterpretation)
        .map_err(bad)?
        .ok_or_else(|| img_err(name, "no PhotometricInterpretation field"))?;
    let bits = ifd
        .find_tag_unsigned_vec::<u16>(Tag::BitsPerSample)
        .map_err(bad)?
        .unwrap_or_else(|| vec![1]);
    let formats = ifd
        .find_tag_unsigned_vec::<u16>(Tag::SampleFormat)
        .map_err(bad)?
        .unwrap_or_else(|| vec![1]);
    let extra = ifd
        .find_tag_unsigned_vec::<u16>(Tag::ExtraSamples)
        .map_err(bad)?
        .unwrap_or_default();
    let planar = ifd
        .find_tag_unsigned::<u16>(Tag::PlanarConfiguration)
        .map_err(bad)?
        .unwrap_or(1)
        == 2;
    let alpha = matches!(extra.first(), Some(1 | 2));
    // GDAL writes three bands of other than 8 bits as BlackIsZero with two unspecified extra
    // samples: three bands of data, restored as three channels.
    let bands = photometric == 1 && spp == 3 && !alpha;
    let keep = match photometric {
        _ if bands => 3,
        0 | 1 if spp >= 1 => 1,
        2 if spp >= 3 => 3,
        _ => {
            return Err(unsupported(format!(
                "{spp} sample{} per pixel with PhotometricInterpretation {}",
                if spp == 1 { "" } else { "s" },
                photometric_name(photometric)
            )))
        }
    };
    if photometric == 0 {
        return Err(unsupported(
            "PhotometricInterpretation WhiteIsZero (inverted gray)".into(),
        ));
    }
    let bits0 = bits[0];
    if bits.iter().any(|&b| b != bits0) {
        return Err(unsupported(format!("mixed BitsPerSample {bits:?}")));
    }
    let format0 = formats[0];
    if formats.iter().any(|&f| f != format0) {
        return Err(unsupported(format!("mixed SampleFormat {formats:?}")));
    }
    let depth = match (format0, bits0) {
        (1, 8) => SampleDepth::U8,
        (1, 16) => SampleDepth::U16,
        (3, 32) | (3, 64) => SampleDepth::F32,
        (f, b) => {
            let kind = match f {
                1 => "unsigned integer",
                2 => "signed integer",
                3 => "float",
                _ => "untyped",
            };
            return Err(unsupported(format!(
                "{b}-bit {kind} samples (SampleFormat {f})"
            )));
        }
    };
    let dropped = (spp > keep).then(|| {
        let others = spp - keep - usize::from(alpha);
        match (alpha, others) {
            (true, 0) => "the alpha channel".to_string(),
            (true, n) => format!("the alpha channel and {n} extra sample(s)"),
            (false, n) => format!("{n} extra sample(s) per pixel"),
        }
    });
    Ok(TiffLayout {
        samples_per_pixel: spp,
        keep,
        planar,
        depth,
        dropped,
        note: bands.then(|| {
            format!("image {name}: three bands with PhotometricInterpretation BlackIsZero are restored as three channels and written as RGB")
        }),
    })
}

fn tiff_decoder<R: std::io::Read + std::io::Seek>(
    reader: R,
    name: &str,
    limits: &ImageLimits,
) -> Result<(tiff::decoder::Decoder<R>, TiffLayout)> {
    let bad = |e: tiff::TiffError| img_err(name, format!("corrupt or unsupported TIFF: {e}"));
    let mut decoder = tiff::decoder::Decoder::new(reader).map_err(bad)?;
    let (w, h) = decoder.dimensions().map_err(bad)?;
    check_size(name, w, h, limits)?;
    let layout = tiff_layout(&mut decoder, name)?;
    let mut tiff_limits = tiff::decoder::Limits::default();
    tiff_limits.decoding_buffer_size = (limits.max_pixels as usize).saturating_mul(16);
    Ok((decoder.with_limits(tiff_limits), layout))
}

/// The kept planes of decoded samples (chunky: interleaved; planar: one plane after another).
fn planes_of<T: Copy>(
    data: &[T],
    n: usize,
    layout: &TiffLayout,
    conv: impl Fn(T) -> f32,
) -> Vec<Vec<f32>> {
    if layout.planar {
        (0..layout.keep)
            .map(|c| data[c * n..(c + 1) * n].iter().map(|&v| conv(v)).collect())
            .collect()
    } else {
        planes_chunky(
            &data[..n * layout.samples_per_pixel],
            layout.samples_per_pixel,
            layout.keep,
            conv,
        )
    }
}

fn decode_tiff(bytes: &[u8], name: &str, limits: &ImageLimits) -> Result<Image> {
    use tiff::decoder::DecodingResult;
    let bad = |e: tiff::TiffError| img_err(name, format!("corrupt or unsupported TIFF: {e}"));
    let (mut decoder, layout) = tiff_decoder(Cursor::new(bytes), name, limits)?;
    let (w, h) = decoder.dimensions().map_err(bad)?;
    let n = w as usize * h as usize;
    let mut result = DecodingResult::U8(Vec::new());
    let planes = decoder.read_image_to_buffer(&mut result).map_err(bad)?;
    if result.as_buffer(0).as_bytes().len() < planes.complete_len {
        return Err(img_err(
            name,
            "the planar image's bands do not fit the decoding limit",
        ));
    }
    let channels = match &result {
        DecodingResult::U8(d) => planes_of(d, n, &layout, |v| v as f32 / 255.0),
        DecodingResult::U16(d) => planes_of(d, n, &layout, |v| v as f32 / 65535.0),
        DecodingResult::F32(d) => planes_of(d, n, &layout, |v| v),
        DecodingResult::F64(d) => planes_of(d, n, &layout, |v| v as f32),
        _ => return Err(img_err(name, "unexpected sample type after decoding")),
    };
    drop(result);
    let mut metadata = super::metadata::read_tiff(&mut decoder);
    if let Some(what) = &layout.dropped {
        metadata
            .warnings
            .push(dropped_warning(name, what, layout.keep));
    }
    metadata.warnings.extend(layout.note.clone());
    let image = Image {
        width: w as usize,
        height: h as usize,
        channels,
        depth: layout.depth,
        metadata,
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

/// Checks a PNG or TIFF completely (header limits, layout, every row or strip decodes, float
/// samples finite) while holding only one row or strip in memory, so a large upload can be
/// validated without the memory of its decoded pixels. Errors are those [`decode_image`] would
/// give.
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
    } else if is_tiff_signature(magic) {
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
    let mut reader = png_setup(reader, name, limits)?;
    let info = reader.info();
    let (width, height) = (info.width as usize, info.height as usize);
    let (color, bit_depth) = reader.output_color_type();
    let depth = match bit_depth {
        png::BitDepth::Sixteen => SampleDepth::U16,
        _ => SampleDepth::U8,
    };
    let channels = png_channels(color).1;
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
    use tiff::decoder::{ChunkType, DecodingResult};
    let bad = |e: tiff::TiffError| img_err(name, format!("corrupt or unsupported TIFF: {e}"));
    let (mut decoder, layout) = tiff_decoder(reader, name, limits)?;
    let (w, h) = decoder.dimensions().map_err(bad)?;
    let chunks = match decoder.get_chunk_type() {
        ChunkType::Strip => decoder.strip_count(),
        ChunkType::Tile => decoder.tile_count(),
    }
    .map_err(bad)?;
    for i in 0..chunks {
        let finite = match decoder.read_chunk(i).map_err(bad)? {
            DecodingResult::F32(d) => d.iter().all(|v| v.is_finite()),
            DecodingResult::F64(d) => d.iter().all(|v| v.is_finite()),
            _ => true,
        };
        if !finite {
            return Err(img_err(
                name,
                format!("non-finite value in strip or tile {i}"),
            ));
        }
    }
    Ok(ImageInfo {
        width: w as usize,
        height: h as usize,
        channels: layout.keep,
        depth: layout.depth,
    })
}

// ---------------------------------------------------------------------------------------------
// Writing

/// Whether a path names a TIFF file (by extension); `.png` is written as PNG, and
/// [`check_writable_as`] refuses any other.
fn is_tiff(path: &std::path::Path) -> bool {
    matches!(
        path.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("tif" | "tiff")
    )
}

/// Whether [`write_image`] can write `path` at `depth` (`None`: the input's, not known yet):
/// the extension must name a format it writes (`.png`, `.tif`, `.tiff`) and the format must
/// hold the depth (PNG holds no floats). The message says why not, for the caller to name its
/// flag; checked before a run, so nothing is computed for a file that cannot be written.
pub fn check_writable_as(
    path: &std::path::Path,
    depth: Option<SampleDepth>,
) -> std::result::Result<(), String> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("png") if depth == Some(SampleDepth::F32) => Err(format!(
            "{} is a PNG, which cannot hold 32-bit float samples (--depth f32): give a .tif path or --depth u16",
            path.display()
        )),
        Some("png" | "tif" | "tiff") => Ok(()),
        Some(other) => Err(format!(
            "no image writer for '.{other}' ({}): give a .png, .tif or .tiff path",
            path.display()
        )),
        None => Err(format!(
            "{} has no extension: give a .png, .tif or .tiff path",
            path.display()
        )),
    }
}

/// What writing an image did: samples clipped to [0, 1] at an integer depth, and the metadata
/// the target format could not hold.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Written {
    pub clipped: usize,
    pub warnings: Vec<String>,
}

/// Encodes `image` at `depth` with its metadata; integer depths clip to [0, 1] and count the
/// clipped samples, so no clipping goes unreported. PNG cannot hold floats: F32 needs a TIFF
/// path.
pub fn write_image(image: &Image, path: &std::path::Path, depth: SampleDepth) -> Result<Written> {
    let name = path.display().to_string();
    check_writable_as(path, Some(depth)).map_err(|m| img_err(&name, m))?;
    let (written, bytes) = encode_image(image, is_tiff(path), depth, &name)?;
    std::fs::write(path, bytes).map_err(|e| Error::io(format!("writing {name}"), e))?;
    Ok(written)
}

/// Interleaves and encodes; returns what was clipped or left out, and the file's bytes.
pub fn encode_image(
    image: &Image,
    tiff: bool,
    depth: SampleDepth,
    name: &str,
) -> Result<(Written, Vec<u8>)> {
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
    let meta = &image.metadata;
    let warnings = if tiff {
        use super::metadata::write_tiff_image;
        use tiff::encoder::{colortype, TiffEncoder};
        let mut enc = TiffEncoder::new(&mut out).map_err(|e| enc_err(e.to_string()))?;
        let r = match (depth, nch) {
            (SampleDepth::U8, 1) => {
                let d: Vec<u8> = quantise(255.0).iter().map(|&v| v as u8).collect();
                write_tiff_image::<_, colortype::Gray8, _>(&mut enc, w, h, meta, |i| {
                    i.write_data(&d)
                })
            }
            (SampleDepth::U8, _) => {
                let d: Vec<u8> = quantise(255.0).iter().map(|&v| v as u8).collect();
                write_tiff_image::<_, colortype::RGB8, _>(&mut enc, w, h, meta, |i| {
                    i.write_data(&d)
                })
            }
            (SampleDepth::U16, 1) => {
                let d: Vec<u16> = quantise(65535.0).iter().map(|&v| v as u16).collect();
                write_tiff_image::<_, colortype::Gray16, _>(&mut enc, w, h, meta, |i| {
                    i.write_data(&d)
                })
            }
            (SampleDepth::U16, _) => {
                let d: Vec<u16> = quantise(65535.0).iter().map(|&v| v as u16).collect();
                write_tiff_image::<_, colortype::RGB16, _>(&mut enc, w, h, meta, |i| {
                    i.write_data(&d)
                })
            }
            (SampleDepth::F32, 1) => {
                write_tiff_image::<_, colortype::Gray32Float, _>(&mut enc, w, h, meta, |i| {
                    i.write_data(&interleaved_f)
                })
            }
            (SampleDepth::F32, _) => {
                write_tiff_image::<_, colortype::RGB32Float, _>(&mut enc, w, h, meta, |i| {
                    i.write_data(&interleaved_f)
                })
            }
        };
        r.map_err(|e| enc_err(e.to_string()))?
    } else {
        let (bit_depth, data) = match depth {
            SampleDepth::U8 => (
                png::BitDepth::Eight,
                quantise(255.0)
                    .iter()
                    .map(|&v| v as u8)
                    .collect::<Vec<u8>>(),
            ),
            SampleDepth::U16 => (
                png::BitDepth::Sixteen,
                quantise(65535.0)
                    .iter()
                    .flat_map(|&v| (v as u16).to_be_bytes())
                    .collect(),
            ),
            SampleDepth::F32 => {
                return Err(img_err(
                    name,
                    "PNG cannot hold 32-bit float samples: write a .tif",
                ))
            }
        };
        let mut info = png::Info::with_size(w, h);
        info.bit_depth = bit_depth;
        info.color_type = if nch == 1 {
            png::ColorType::Grayscale
        } else {
            png::ColorType::Rgb
        };
        let warnings = super::metadata::fill_png_info(meta, &mut info);
        let mut encoder =
            png::Encoder::with_info(&mut out, info).map_err(|e| enc_err(e.to_string()))?;
        // fdeflate's PNG-tuned compression: several times faster than zlib's default level on a
        // 20 MP frame, for files somewhat larger.
        encoder.set_compression(png::Compression::Fast);
        let mut writer = encoder.write_header().map_err(|e| enc_err(e.to_string()))?;
        writer
            .write_image_data(&data)
            .map_err(|e| enc_err(e.to_string()))?;
        writer.finish().map_err(|e| enc_err(e.to_string()))?;
        warnings
    };
    Ok((Written { clipped, warnings }, out.into_inner()))
}

/// A view of `image` no side of which is over `max_side` pixels: the mean of each
/// `k` x `k` block (`k` the smallest whole factor that fits; edge blocks are partial), no
/// metadata, 8-bit (what a browser shows). An image that fits is copied whole.
pub fn preview(image: &Image, max_side: usize) -> Image {
    let max_side = max_side.max(1);
    let k = image.width.max(image.height).div_ceil(max_side).max(1);
    let (w, h) = (image.width.div_ceil(k), image.height.div_ceil(k));
    let channels = image
        .channels
        .iter()
        .map(|plane| {
            let mut sums = vec![0f64; w * h];
            let mut counts = vec![0u32; w * h];
            for y in 0..image.height {
                let row = &plane[y * image.width..(y + 1) * image.width];
                let out = (y / k) * w;
                for (x, &v) in row.iter().enumerate() {
                    if v.is_finite() {
                        sums[out + x / k] += f64::from(v);
                        counts[out + x / k] += 1;
                    }
                }
            }
            sums.iter()
                .zip(&counts)
                .map(|(&s, &n)| {
                    if n > 0 {
                        (s / f64::from(n)) as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        })
        .collect();
    Image::new(w, h, channels, SampleDepth::U8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_preview_averages_blocks_to_fit_its_bound() {
        let plane: Vec<f32> = (0..10 * 4).map(|i| (i % 10) as f32 / 10.0).collect();
        let image = Image::gray(10, 4, plane, SampleDepth::U16);
        let small = preview(&image, 4);
        // k = ceil(10 / 4) = 3: 4 x 2, the last column of blocks one pixel wide.
        assert_eq!((small.width, small.height), (4, 2));
        assert_eq!(small.depth, SampleDepth::U8);
        assert!((small.channels[0][0] - 0.1).abs() < 1e-6);
        assert!((small.channels[0][3] - 0.9).abs() < 1e-6);
        assert_eq!(preview(&image, 64).channels, image.channels);
    }

    fn ramp(nch: usize, depth: SampleDepth) -> Image {
        let (w, h) = (7, 5);
        let channels = (0..nch)
            .map(|c| {
                (0..w * h)
                    .map(|i| ((i * (c + 1)) % 35) as f32 / 34.0)
                    .collect()
            })
            .collect();
        Image::new(w, h, channels, depth)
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
                let (written, bytes) = encode_image(&img, tiff, depth, "t").unwrap();
                assert_eq!(written, Written::default());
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
            let img = Image::new(3, 2, vec![values.to_vec(); nch], SampleDepth::U16);
            for (tiff, depth) in [
                (false, SampleDepth::U8),
                (false, SampleDepth::U16),
                (true, SampleDepth::U16),
            ] {
                let (written, bytes) = encode_image(&img, tiff, depth, "t").unwrap();
                assert_eq!(written.clipped, 4 * nch, "{tiff} {depth:?}");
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
            encode_image(&hot, false, SampleDepth::U8, "t")
                .unwrap()
                .0
                .clipped,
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

    /// Reads a `.npy` written by numpy: shape and samples as f64 (integers unscaled).
    fn npy(path: &std::path::Path) -> (Vec<u64>, Vec<f64>) {
        let bytes = std::fs::read(path).unwrap();
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        let shape = file.shape().to_vec();
        let descr = file.dtype().descr();
        let values: Vec<f64> = match descr.as_str() {
            "'|u1'" => file
                .into_vec::<u8>()
                .unwrap()
                .into_iter()
                .map(f64::from)
                .collect(),
            "'<u2'" => file
                .into_vec::<u16>()
                .unwrap()
                .into_iter()
                .map(f64::from)
                .collect(),
            "'<f4'" => file
                .into_vec::<f32>()
                .unwrap()
                .into_iter()
                .map(f64::from)
                .collect(),
            "'<f8'" => file.into_vec::<f64>().unwrap(),
            other => panic!("{}: dtype {other}", path.display()),
        };
        (shape, values)
    }

    /// Every file `tests/data/make_images.py` wrote with tifffile, rasterio (GDAL) and Pillow,
    /// one per layout, reads with the pixels numpy wrote beside it; an alpha channel is dropped
    /// with a warning naming the file; the unsupported layouts are refused naming the file and
    /// what is unsupported; streaming inspection agrees with decoding.
    #[test]
    fn files_other_tools_wrote_read_with_the_values_they_hold() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/images");
        let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
        let manifest: serde_json::Value = serde_json::from_str(&text).unwrap();
        let limits = ImageLimits::default();
        let files = manifest["files"].as_array().unwrap();
        assert!(files.len() >= 20, "{} files", files.len());
        for f in files {
            let name = f["file"].as_str().unwrap();
            let path = dir.join(name);
            let img = read_image(&path, &limits).unwrap_or_else(|e| panic!("{name}: {e}"));
            let keep = f["keep"].as_u64().unwrap() as usize;
            let depth: SampleDepth = serde_json::from_value(f["depth"].clone()).unwrap();
            assert_eq!((img.width, img.height), (64, 48), "{name}");
            assert_eq!((img.channels.len(), img.depth), (keep, depth), "{name}");
            let (shape, values) = npy(&dir.join(f["pixels"].as_str().unwrap()));
            assert_eq!(&shape[..2], &[48, 64], "{name}");
            let stride = shape.get(2).copied().unwrap_or(1) as usize;
            let scale = match name {
                _ if depth == SampleDepth::F32 => 1.0,
                _ if depth == SampleDepth::U16 => 65535.0,
                _ => 255.0,
            };
            for (c, plane) in img.channels.iter().enumerate() {
                for (i, &got) in plane.iter().enumerate() {
                    let want = values[i * stride + c] / scale;
                    assert!(
                        (got as f64 - want).abs() <= 1e-6,
                        "{name}: channel {c}, pixel ({}, {}): {got} != {want}",
                        i % 64,
                        i / 64
                    );
                }
            }
            let warned = img.metadata.warnings.iter().any(|w| w.contains(name));
            match f["dropped"].as_str() {
                Some(what) => assert!(
                    warned && img.metadata.warnings.iter().any(|w| w.contains(what)),
                    "{name}: {:?}",
                    img.metadata.warnings
                ),
                None => assert!(
                    !img.metadata.warnings.iter().any(|w| w.contains("dropped")),
                    "{name}: {:?}",
                    img.metadata.warnings
                ),
            }
            let file = std::fs::File::open(&path).unwrap();
            let info = inspect_image(file, name, &limits).unwrap();
            assert_eq!(
                (info.width, info.height, info.channels, info.depth),
                (64, 48, keep, depth),
                "{name}"
            );
        }
        for e in manifest["errors"].as_array().unwrap() {
            let name = e["file"].as_str().unwrap();
            let path = dir.join(name);
            let msg = read_image(&path, &limits).unwrap_err().to_string();
            let streamed = inspect_image(
                std::fs::File::open(&path).unwrap(),
                &path.display().to_string(),
                &limits,
            )
            .unwrap_err()
            .to_string();
            for m in [&msg, &streamed] {
                assert!(m.contains(name), "{m}");
                for w in e["words"].as_array().unwrap() {
                    assert!(m.contains(w.as_str().unwrap()), "{name}: {m}");
                }
            }
        }
    }
}
