//! What an image file says beyond its pixels, carried from the input to the restored output:
//! the reader fills [`Metadata`], the restoration copies it, the writer writes it, so the CLI,
//! the service and the simulator keep a capture's metadata without code of their own.
//!
//! The carrier is TIFF's: the fields of the image's directory (IFD) other than those describing
//! the pixel layout, with their sub-directories (EXIF, GPS, interoperability), stored as raw
//! values. That holds GeoTIFF (33550, 33922, 34264, 34735-34737), GDAL metadata and nodata
//! (42112, 42113), ImageDescription, DateTime, Make, Model, the EXIF IFD, XMP (700), the ICC
//! profile (34675) and any private tag. A PNG's metadata maps onto it: `iCCP` to 34675, the
//! XMP `iTXt` to 700, `eXIf` to its directory and sub-directories (parsed by `kamadak-exif`);
//! its other text chunks, `pHYs`, `gAMA`, `cHRM` and `sRGB` are kept beside. Written as TIFF
//! everything is kept; written as PNG what PNG can hold is (ICC, XMP, EXIF-able fields in
//! `eXIf`, text), and every field a target format cannot hold is named in a warning. `Software`
//! is always this program.

use std::collections::BTreeMap;
use std::io::{Read, Seek, Write};

/// Tag numbers the metadata treats specially.
pub mod tag {
    pub const IMAGE_DESCRIPTION: u16 = 270;
    pub const MAKE: u16 = 271;
    pub const MODEL: u16 = 272;
    pub const ORIENTATION: u16 = 274;
    pub const X_RESOLUTION: u16 = 282;
    pub const Y_RESOLUTION: u16 = 283;
    pub const RESOLUTION_UNIT: u16 = 296;
    pub const SOFTWARE: u16 = 305;
    pub const DATE_TIME: u16 = 306;
    pub const ARTIST: u16 = 315;
    pub const HOST_COMPUTER: u16 = 316;
    pub const XMP: u16 = 700;
    pub const COPYRIGHT: u16 = 33432;
    pub const ICC_PROFILE: u16 = 34675;
    pub const EXIF_IFD: u16 = 34665;
    pub const GPS_IFD: u16 = 34853;
    pub const INTEROP_IFD: u16 = 40965;
}

/// Tags of a directory that point to a sub-directory this module reads and writes.
const SUB_IFD_TAGS: [u16; 3] = [tag::EXIF_IFD, tag::GPS_IFD, tag::INTEROP_IFD];

/// Fields that describe how the pixels are stored: written by the encoder for the output's own
/// layout, never copied (with `Software`, which names the writer).
const LAYOUT_TAGS: [u16; 37] = [
    254,
    255,
    256,
    257,
    258,
    259,
    262,
    263,
    264,
    265,
    266,
    269,
    273,
    277,
    278,
    279,
    280,
    281,
    284,
    288,
    289,
    290,
    291,
    292,
    293,
    317,
    320,
    322,
    323,
    324,
    325,
    338,
    339,
    340,
    341,
    347,
    tag::SOFTWARE,
];

/// Old-style JPEG and YCbCr fields (512-521, 529-532): layout too.
fn is_layout(t: u16) -> bool {
    LAYOUT_TAGS.contains(&t) || (512..=521).contains(&t) || (529..=532).contains(&t)
}

/// Fields that an EXIF IFD0 (PNG `eXIf`) holds beside the sub-directories.
const EXIF_IFD0_TAGS: [u16; 11] = [
    tag::IMAGE_DESCRIPTION,
    tag::MAKE,
    tag::MODEL,
    tag::ORIENTATION,
    tag::X_RESOLUTION,
    tag::Y_RESOLUTION,
    tag::RESOLUTION_UNIT,
    tag::DATE_TIME,
    tag::ARTIST,
    tag::HOST_COMPUTER,
    tag::COPYRIGHT,
];

/// A name for a tag in messages.
pub fn tag_name(t: u16) -> String {
    let name = match t {
        270 => "ImageDescription",
        271 => "Make",
        272 => "Model",
        274 => "Orientation",
        282 => "XResolution",
        283 => "YResolution",
        296 => "ResolutionUnit",
        305 => "Software",
        306 => "DateTime",
        315 => "Artist",
        316 => "HostComputer",
        330 => "SubIFDs",
        700 => "XMP",
        33432 => "Copyright",
        33550 => "ModelPixelScale (GeoTIFF)",
        33922 => "ModelTiepoint (GeoTIFF)",
        34264 => "ModelTransformation (GeoTIFF)",
        34665 => "EXIF IFD",
        34675 => "ICC profile",
        34735 => "GeoKeyDirectory (GeoTIFF)",
        34736 => "GeoDoubleParams (GeoTIFF)",
        34737 => "GeoAsciiParams (GeoTIFF)",
        34853 => "GPS IFD",
        40965 => "Interoperability IFD",
        42112 => "GDAL_METADATA",
        42113 => "GDAL_NODATA",
        _ => "",
    };
    if name.is_empty() {
        format!("tag {t}")
    } else {
        format!("tag {t} {name}")
    }
}

/// One field as stored: TIFF type code, count, and the value's bytes in native byte order.
#[derive(Debug, Clone, PartialEq)]
pub struct TiffField {
    pub type_code: u16,
    pub count: u64,
    pub bytes: Vec<u8>,
}

impl TiffField {
    /// An ASCII field (NUL-terminated).
    pub fn ascii(text: &str) -> Self {
        let mut bytes = text.as_bytes().to_vec();
        bytes.push(0);
        TiffField {
            type_code: 2,
            count: bytes.len() as u64,
            bytes,
        }
    }

    /// An UNDEFINED (raw bytes) field.
    pub fn undefined(bytes: Vec<u8>) -> Self {
        TiffField {
            type_code: 7,
            count: bytes.len() as u64,
            bytes,
        }
    }

    /// The text of an ASCII or byte field, without its trailing NULs.
    pub fn text(&self) -> Option<String> {
        matches!(self.type_code, 1 | 2 | 7).then(|| {
            let end = self
                .bytes
                .iter()
                .rposition(|&b| b != 0)
                .map_or(0, |i| i + 1);
            String::from_utf8_lossy(&self.bytes[..end]).into_owned()
        })
    }
}

/// A directory's kept fields and the sub-directories its pointer tags lead to.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Ifd {
    pub fields: BTreeMap<u16, TiffField>,
    /// Pointer tag (EXIF, GPS, interoperability) -> the directory it points to.
    pub sub: BTreeMap<u16, Ifd>,
}

impl Ifd {
    pub fn is_empty(&self) -> bool {
        self.fields.is_empty() && self.sub.is_empty()
    }
}

/// The PNG chunks kept beside the TIFF-style fields.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PngExtras {
    pub text: Vec<png::text_metadata::TEXtChunk>,
    pub ztext: Vec<png::text_metadata::ZTXtChunk>,
    pub itext: Vec<png::text_metadata::ITXtChunk>,
    /// `pHYs`: pixels per unit in x and y, and whether the unit is the metre.
    pub pixel_dims: Option<(u32, u32, bool)>,
    pub gamma: Option<png::ScaledFloat>,
    pub chromaticities: Option<png::SourceChromaticities>,
    pub srgb: Option<png::SrgbRenderingIntent>,
}

/// An image file's metadata (see the module documentation).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Metadata {
    /// The image directory's fields other than its layout, with its sub-directories.
    pub ifd: Ifd,
    /// What only a PNG holds.
    pub png: PngExtras,
    /// What reading left out (an alpha channel, unreadable metadata): for the report; not
    /// written.
    pub warnings: Vec<String>,
}

/// `svdeblur <version>`, the `Software` of every file written.
pub fn software() -> String {
    format!("svdeblur {}", env!("CARGO_PKG_VERSION"))
}

/// The XMP keyword of a PNG iTXt chunk.
const XMP_KEYWORD: &str = "XML:com.adobe.xmp";

fn type_size(type_code: u16) -> Option<usize> {
    Some(match type_code {
        1 | 2 | 6 | 7 => 1,
        3 | 8 => 2,
        4 | 9 | 11 | 13 => 4,
        5 | 10 | 12 | 16 | 17 | 18 => 8,
        _ => return None,
    })
}

// ---------------------------------------------------------------------------------------------
// TIFF

/// Reads the current image's metadata from a TIFF decoder.
pub fn read_tiff<R: Read + Seek>(decoder: &mut tiff::decoder::Decoder<R>) -> Metadata {
    let mut warnings = Vec::new();
    let dir: tiff::Directory = decoder
        .image_ifd()
        .directory()
        .iter()
        .map(|(t, e)| (t, e.clone()))
        .collect();
    let ifd = read_ifd(decoder, &dir, &mut warnings, 0);
    Metadata {
        ifd,
        png: PngExtras::default(),
        warnings,
    }
}

fn read_ifd<R: Read + Seek>(
    decoder: &mut tiff::decoder::Decoder<R>,
    dir: &tiff::Directory,
    warnings: &mut Vec<String>,
    depth: usize,
) -> Ifd {
    use tiff::tags::{ByteOrder, Type, ValueBuffer};
    let mut out = Ifd::default();
    let tags: Vec<tiff::tags::Tag> = dir.iter().map(|(t, _)| t).collect();
    for t in tags {
        let n = t.to_u16();
        if depth == 0 && is_layout(n) {
            continue;
        }
        if n == 330 {
            warnings.push(format!(
                "input metadata: {} (reduced-resolution or other sub-images) is not kept",
                tag_name(n)
            ));
            continue;
        }
        let mut buf = ValueBuffer::empty(Type::BYTE);
        let read = decoder.read_directory_tags(dir).find_tag_buf(t, &mut buf);
        if let Err(e) = read {
            warnings.push(format!(
                "input metadata: {} is unreadable ({e}); not kept",
                tag_name(n)
            ));
            continue;
        }
        buf.set_byte_order(ByteOrder::native());
        let type_code = buf.data_type().to_u16();
        let field = TiffField {
            type_code,
            count: buf.count(),
            bytes: buf.as_bytes().to_vec(),
        };
        if SUB_IFD_TAGS.contains(&n) && depth < 2 {
            let offset = match (type_code, field.bytes.len()) {
                (4 | 13, 4) => u32::from_ne_bytes(field.bytes[..4].try_into().expect("4")) as u64,
                (16 | 18, 8) => u64::from_ne_bytes(field.bytes[..8].try_into().expect("8")),
                _ => {
                    warnings.push(format!(
                        "input metadata: {} is not an offset; not kept",
                        tag_name(n)
                    ));
                    continue;
                }
            };
            match decoder.read_directory(tiff::tags::IfdPointer(offset)) {
                Ok(sub) => {
                    let sub = read_ifd(decoder, &sub, warnings, depth + 1);
                    out.sub.insert(n, sub);
                }
                Err(e) => warnings.push(format!(
                    "input metadata: {} is unreadable ({e}); not kept",
                    tag_name(n)
                )),
            }
            continue;
        }
        if matches!(type_code, 13 | 18) {
            warnings.push(format!(
                "input metadata: {} points into the file (type IFD) and is not kept",
                tag_name(n)
            ));
            continue;
        }
        out.fields.insert(n, field);
    }
    out
}

/// A field as classic TIFF can hold it: 64-bit integers (BigTIFF) narrowed to 32 bits where
/// every value fits.
fn classic(field: &TiffField) -> Option<TiffField> {
    let narrow = |signed: bool| -> Option<TiffField> {
        let mut bytes = Vec::with_capacity(field.bytes.len() / 2);
        for c in field.bytes.chunks_exact(8) {
            let raw: [u8; 8] = c.try_into().expect("8 bytes");
            if signed {
                let v = i32::try_from(i64::from_ne_bytes(raw)).ok()?;
                bytes.extend_from_slice(&v.to_ne_bytes());
            } else {
                let v = u32::try_from(u64::from_ne_bytes(raw)).ok()?;
                bytes.extend_from_slice(&v.to_ne_bytes());
            }
        }
        Some(TiffField {
            type_code: if signed { 9 } else { 4 },
            count: field.count,
            bytes,
        })
    };
    match field.type_code {
        16 => narrow(false),
        17 => narrow(true),
        t if type_size(t).is_some() => Some(field.clone()),
        _ => None,
    }
}

/// Writes the sub-directories of `ifd` into the file (depth first) and returns the pointer
/// fields the parent directory needs.
fn write_subdirectories<W: Write + Seek>(
    encoder: &mut tiff::encoder::TiffEncoder<W>,
    ifd: &Ifd,
    warnings: &mut Vec<String>,
) -> tiff::TiffResult<Vec<(u16, TiffField)>> {
    let mut pointers = Vec::new();
    for (&pointer_tag, sub) in &ifd.sub {
        let nested = write_subdirectories(encoder, sub, warnings)?;
        let mut dir = encoder.extra_directory()?;
        write_fields(&mut dir, &sub.fields, warnings)?;
        for (t, f) in &nested {
            write_field(&mut dir, *t, f)?;
        }
        let offset = dir.finish_with_offsets()?;
        pointers.push((
            pointer_tag,
            TiffField {
                type_code: 4,
                count: 1,
                bytes: offset.offset.to_ne_bytes().to_vec(),
            },
        ));
    }
    Ok(pointers)
}

fn write_field<W: Write + Seek, K: tiff::encoder::TiffKind>(
    dir: &mut tiff::encoder::DirectoryEncoder<'_, W, K>,
    t: u16,
    field: &TiffField,
) -> tiff::TiffResult<()> {
    let ty = tiff::tags::Type::from_u16(field.type_code).expect("checked type");
    let entry = dir.write_entry_bytes(ty, &field.bytes)?;
    let mut one = tiff::Directory::empty();
    one.extend([(tiff::tags::Tag::from_u16_exhaustive(t), entry)]);
    dir.extend_from(&one);
    Ok(())
}

fn write_fields<W: Write + Seek, K: tiff::encoder::TiffKind>(
    dir: &mut tiff::encoder::DirectoryEncoder<'_, W, K>,
    fields: &BTreeMap<u16, TiffField>,
    warnings: &mut Vec<String>,
) -> tiff::TiffResult<()> {
    for (&t, f) in fields {
        match classic(f) {
            Some(f) => write_field(dir, t, &f)?,
            None => warnings.push(format!(
                "output metadata: {} (type {}) cannot be written to a TIFF; not kept",
                tag_name(t),
                f.type_code
            )),
        }
    }
    Ok(())
}

/// The fields and sub-directories a TIFF output carries, with what PNG-only metadata becomes
/// (text chunks with a TIFF field, `pHYs` as resolution); the rest is named in `warnings`.
fn tiff_view(meta: &Metadata, warnings: &mut Vec<String>) -> Ifd {
    let mut ifd = meta.ifd.clone();
    let mut text_to = |keyword: &str, text: String| {
        let t = match keyword {
            "Description" | "Title" => Some(tag::IMAGE_DESCRIPTION),
            "Author" => Some(tag::ARTIST),
            "Copyright" => Some(tag::COPYRIGHT),
            XMP_KEYWORD => Some(tag::XMP),
            "Software" => return,
            _ => None,
        };
        match t {
            Some(t) if !ifd.fields.contains_key(&t) => {
                let field = if t == tag::XMP {
                    TiffField {
                        type_code: 1,
                        count: text.len() as u64,
                        bytes: text.into_bytes(),
                    }
                } else {
                    TiffField::ascii(&text)
                };
                ifd.fields.insert(t, field);
            }
            Some(_) => {}
            None => warnings.push(format!(
                "output metadata: the PNG text chunk '{keyword}' has no TIFF field; not kept"
            )),
        }
    };
    let png = &meta.png;
    for c in &png.text {
        text_to(&c.keyword, c.text.clone());
    }
    for c in &png.ztext {
        if let Ok(text) = c.get_text() {
            text_to(&c.keyword, text);
        }
    }
    for c in &png.itext {
        if let Ok(text) = c.get_text() {
            text_to(&c.keyword, text);
        }
    }
    if let Some((xppu, yppu, metre)) = png.pixel_dims {
        if metre && !ifd.fields.contains_key(&tag::X_RESOLUTION) {
            // Pixels per metre as pixels per centimetre (ResolutionUnit 3), as a rational.
            let rational = |ppm: u32| {
                let mut bytes = ppm.to_ne_bytes().to_vec();
                bytes.extend_from_slice(&100u32.to_ne_bytes());
                TiffField {
                    type_code: 5,
                    count: 1,
                    bytes,
                }
            };
            ifd.fields.insert(tag::X_RESOLUTION, rational(xppu));
            ifd.fields.insert(tag::Y_RESOLUTION, rational(yppu));
            ifd.fields.insert(
                tag::RESOLUTION_UNIT,
                TiffField {
                    type_code: 3,
                    count: 1,
                    bytes: 3u16.to_ne_bytes().to_vec(),
                },
            );
        }
    }
    for (present, what) in [
        (png.gamma.is_some(), "gAMA"),
        (png.chromaticities.is_some(), "cHRM"),
        (png.srgb.is_some(), "sRGB"),
    ] {
        if present {
            warnings.push(format!(
                "output metadata: the PNG {what} chunk has no TIFF field; not kept"
            ));
        }
    }
    ifd
}

/// Writes one image directory with `meta` (the image itself through `write_pixels`), then the
/// `Software` field. Returns what could not be kept.
pub fn write_tiff_image<W, C, F>(
    encoder: &mut tiff::encoder::TiffEncoder<W>,
    width: u32,
    height: u32,
    meta: &Metadata,
    write_pixels: F,
) -> tiff::TiffResult<Vec<String>>
where
    W: Write + Seek,
    C: tiff::encoder::colortype::ColorType,
    F: FnOnce(
        tiff::encoder::ImageEncoder<'_, W, C, tiff::encoder::TiffKindStandard>,
    ) -> tiff::TiffResult<()>,
{
    let mut warnings = Vec::new();
    let ifd = tiff_view(meta, &mut warnings);
    let pointers = write_subdirectories(encoder, &ifd, &mut warnings)?;
    let mut image = encoder.new_image::<C>(width, height)?;
    write_fields(image.encoder(), &ifd.fields, &mut warnings)?;
    for (t, f) in &pointers {
        write_field(image.encoder(), *t, f)?;
    }
    write_field(
        image.encoder(),
        tag::SOFTWARE,
        &TiffField::ascii(&software()),
    )?;
    write_pixels(image)?;
    Ok(warnings)
}

// ---------------------------------------------------------------------------------------------
// PNG

/// The metadata of a PNG whose chunks `info` holds (all of them: read after the image data).
pub fn read_png(info: &png::Info<'_>) -> Metadata {
    let mut meta = Metadata::default();
    if let Some(icc) = &info.icc_profile {
        meta.ifd
            .fields
            .insert(tag::ICC_PROFILE, TiffField::undefined(icc.to_vec()));
    }
    if let Some(exif) = &info.exif_metadata {
        match parse_exif(exif) {
            Ok(ifd) => {
                meta.ifd.fields.extend(ifd.fields);
                meta.ifd.sub.extend(ifd.sub);
            }
            Err(e) => meta.warnings.push(format!(
                "input metadata: the eXIf chunk is unreadable ({e}); not kept"
            )),
        }
    }
    let png = &mut meta.png;
    for c in &info.uncompressed_latin1_text {
        if c.keyword != "Software" {
            png.text.push(c.clone());
        }
    }
    for c in &info.compressed_latin1_text {
        if c.keyword != "Software" {
            png.ztext.push(c.clone());
        }
    }
    for c in &info.utf8_text {
        if c.keyword == XMP_KEYWORD {
            if let Ok(text) = c.get_text() {
                meta.ifd.fields.insert(
                    tag::XMP,
                    TiffField {
                        type_code: 1,
                        count: text.len() as u64,
                        bytes: text.into_bytes(),
                    },
                );
                continue;
            }
        }
        if c.keyword != "Software" {
            png.itext.push(c.clone());
        }
    }
    png.pixel_dims = info
        .pixel_dims
        .map(|d| (d.xppu, d.yppu, d.unit == png::Unit::Meter));
    png.gamma = info.gama_chunk;
    png.chromaticities = info.chrm_chunk;
    png.srgb = info.srgb;
    meta
}

/// Parses an EXIF blob (a TIFF header and IFD0, as in PNG `eXIf`) into a directory.
fn parse_exif(blob: &[u8]) -> Result<Ifd, String> {
    use exif::{Context, In, Value};
    let parsed = exif::Reader::new()
        .read_raw(blob.to_vec())
        .map_err(|e| e.to_string())?;
    let mut out = Ifd::default();
    for f in parsed.fields() {
        if f.ifd_num != In::PRIMARY {
            continue;
        }
        let n = f.tag.number();
        if SUB_IFD_TAGS.contains(&n) && f.tag.context() == Context::Tiff || n == tag::INTEROP_IFD {
            continue;
        }
        let (type_code, count, bytes): (u16, usize, Vec<u8>) = match &f.value {
            Value::Byte(v) => (1, v.len(), v.clone()),
            Value::Ascii(parts) => {
                let mut b = Vec::new();
                for p in parts {
                    b.extend_from_slice(p);
                    b.push(0);
                }
                (2, b.len(), b)
            }
            Value::Short(v) => (3, v.len(), v.iter().flat_map(|x| x.to_ne_bytes()).collect()),
            Value::Long(v) => (4, v.len(), v.iter().flat_map(|x| x.to_ne_bytes()).collect()),
            Value::Rational(v) => (
                5,
                v.len(),
                v.iter()
                    .flat_map(|r| [r.num.to_ne_bytes(), r.denom.to_ne_bytes()].concat())
                    .collect(),
            ),
            Value::SByte(v) => (6, v.len(), v.iter().map(|&x| x as u8).collect()),
            Value::Undefined(v, _) => (7, v.len(), v.clone()),
            Value::SShort(v) => (8, v.len(), v.iter().flat_map(|x| x.to_ne_bytes()).collect()),
            Value::SLong(v) => (9, v.len(), v.iter().flat_map(|x| x.to_ne_bytes()).collect()),
            Value::SRational(v) => (
                10,
                v.len(),
                v.iter()
                    .flat_map(|r| [r.num.to_ne_bytes(), r.denom.to_ne_bytes()].concat())
                    .collect(),
            ),
            Value::Float(v) => (
                11,
                v.len(),
                v.iter().flat_map(|x| x.to_ne_bytes()).collect(),
            ),
            Value::Double(v) => (
                12,
                v.len(),
                v.iter().flat_map(|x| x.to_ne_bytes()).collect(),
            ),
            Value::Unknown(..) => continue,
        };
        let field = TiffField {
            type_code,
            count: count as u64,
            bytes,
        };
        let target = match f.tag.context() {
            Context::Tiff => &mut out,
            Context::Exif => out.sub.entry(tag::EXIF_IFD).or_default(),
            Context::Gps => out.sub.entry(tag::GPS_IFD).or_default(),
            Context::Interop => out
                .sub
                .entry(tag::EXIF_IFD)
                .or_default()
                .sub
                .entry(tag::INTEROP_IFD)
                .or_default(),
            _ => continue,
        };
        target.fields.insert(n, field);
    }
    Ok(out)
}

/// An EXIF blob (TIFF header and IFD0) of the EXIF-able fields of `ifd` and its
/// sub-directories; `None` when there is nothing to put in it.
fn exif_blob(ifd: &Ifd, warnings: &mut Vec<String>) -> Option<Vec<u8>> {
    let ifd0 = Ifd {
        fields: ifd
            .fields
            .iter()
            .filter(|(t, _)| EXIF_IFD0_TAGS.contains(t))
            .map(|(t, f)| (*t, f.clone()))
            .collect(),
        sub: ifd.sub.clone(),
    };
    if ifd0.is_empty() {
        return None;
    }
    let mut out = std::io::Cursor::new(Vec::new());
    let written = (|| -> tiff::TiffResult<()> {
        let mut encoder = tiff::encoder::TiffEncoder::new(&mut out)?;
        let pointers = write_subdirectories(&mut encoder, &ifd0, warnings)?;
        let mut dir = encoder.image_directory()?;
        write_fields(&mut dir, &ifd0.fields, warnings)?;
        for (t, f) in &pointers {
            write_field(&mut dir, *t, f)?;
        }
        dir.finish()
    })();
    match written {
        Ok(()) => Some(out.into_inner()),
        Err(e) => {
            warnings.push(format!(
                "output metadata: EXIF cannot be encoded ({e}); not kept"
            ));
            None
        }
    }
}

/// Puts `meta` into the PNG `info` being written; returns what PNG cannot hold.
pub fn fill_png_info(meta: &Metadata, info: &mut png::Info<'static>) -> Vec<String> {
    let mut warnings = Vec::new();
    let ifd = &meta.ifd;
    let mut unheld: Vec<u16> = Vec::new();
    for (&t, f) in &ifd.fields {
        match t {
            tag::ICC_PROFILE => info.icc_profile = Some(f.bytes.clone().into()),
            tag::XMP => {
                if let Some(text) = f.text() {
                    info.utf8_text
                        .push(png::text_metadata::ITXtChunk::new(XMP_KEYWORD, text));
                }
            }
            t if EXIF_IFD0_TAGS.contains(&t) => {}
            t => unheld.push(t),
        }
    }
    if !unheld.is_empty() {
        let names: Vec<String> = unheld.iter().map(|&t| tag_name(t)).collect();
        warnings.push(format!(
            "output metadata: PNG cannot hold {} (write a .tif to keep them); not kept",
            names.join(", ")
        ));
    }
    info.exif_metadata = exif_blob(ifd, &mut warnings).map(Into::into);
    let png = &meta.png;
    info.uncompressed_latin1_text
        .extend(png.text.iter().cloned());
    info.compressed_latin1_text
        .extend(png.ztext.iter().cloned());
    info.utf8_text.extend(png.itext.iter().cloned());
    info.uncompressed_latin1_text
        .push(png::text_metadata::TEXtChunk::new("Software", software()));
    info.pixel_dims = png
        .pixel_dims
        .map(|(xppu, yppu, metre)| png::PixelDimensions {
            xppu,
            yppu,
            unit: if metre {
                png::Unit::Meter
            } else {
                png::Unit::Unspecified
            },
        });
    info.gama_chunk = png.gamma;
    info.source_gamma = png.gamma;
    info.chrm_chunk = png.chromaticities;
    info.source_chromaticities = png.chromaticities;
    info.srgb = png.srgb;
    warnings
}
