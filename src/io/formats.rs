//! The interchange formats, one reader and one writer each:
//! - PSD stream CSV: header `t`, then per PSD `<id>.x`, `<id>.y` (module volts) and optionally
//!   `<id>.sum`, or raw electrode currents `<id>.i1` .. `<id>.i4` (converted by Eq. 1-2); the
//!   tiles of a PSD array as `<id>.<u>.<v>.x` etc., each with its sum.
//! - Calibration JSON (see `sensor::calibration`).
//! - Capture JSON: `{"exposure_start_s", "exposure_end_s", "window_tolerance_s"}` in the
//!   stream's time base, checked against the stream by `sensor::window`; other fields are kept.
//! - PSF grid: `psf_grid.npy` (float32, shape (Gy, Gx, k, k)) with `psf_grid.json` beside it.
//!
//! Errors name the source, and the line and column (CSV) or field (JSON) that was wrong.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::psf::PsfGrid;
use crate::sensor::calibration::CalibrationRecord;
use crate::sensor::psd::{position_from_currents, sum_from_currents};
use crate::sensor::window;
use crate::sensor::{Calibration, PsdChannel, PsdStream};
use crate::{Error, Result};

/// The columns a PSD has in the CSV header.
#[derive(Debug, Default)]
struct PsdColumns {
    x: Option<usize>,
    y: Option<usize>,
    sum: Option<usize>,
    currents: [Option<usize>; 4],
}

/// The field separator of a CSV, from its header (the first line that is neither blank nor a
/// `#` comment): a comma if it has one, else a semicolon, else a tab; with none of them (one
/// column) a comma.
fn sniff_delimiter(header: &str) -> u8 {
    [b',', b';', b'\t']
        .into_iter()
        .find(|d| header.as_bytes().contains(d))
        .unwrap_or(b',')
}

/// Reads the lines up to and including the header; returns them and the header's separator.
fn read_header_lines<R: std::io::BufRead>(reader: &mut R, source: &str) -> Result<(Vec<u8>, u8)> {
    let mut head = Vec::new();
    loop {
        let start = head.len();
        let n = reader
            .read_until(b'\n', &mut head)
            .map_err(|e| Error::io(format!("reading {source}"), e))?;
        let line = String::from_utf8_lossy(&head[start..]);
        let line = line.trim();
        if n == 0 || !(line.is_empty() || line.starts_with('#')) {
            let delimiter = sniff_delimiter(line);
            return Ok((head, delimiter));
        }
    }
}

/// Reads a PSD stream CSV. Every PSD id must be in `calibration` (whose `L_mm` and `range_v`
/// convert currents to module volts: `V = X / (L/2) * range_v` with `X` from Eq. 1). Times must
/// be strictly increasing; a non-numeric or non-finite cell is an error naming its line and column.
/// Fields are separated by commas, semicolons or tabs (found from the header); with semicolons
/// or tabs a decimal comma (`0,25`) is read as a decimal point.
pub fn read_psd_csv<R: Read>(
    reader: R,
    source: &str,
    calibration: &Calibration,
) -> Result<PsdStream> {
    let mut reader = std::io::BufReader::new(reader);
    let (head, delimiter) = read_header_lines(&mut reader, source)?;
    let decimal_comma = delimiter != b',';
    let mut csv = csv::ReaderBuilder::new()
        .delimiter(delimiter)
        .trim(csv::Trim::All)
        .comment(Some(b'#'))
        .flexible(false)
        .from_reader(std::io::Cursor::new(head).chain(reader));
    let header = csv
        .headers()
        .map_err(|e| Error::input(source, "line 1", format!("cannot read the header: {e}")))?
        .clone();
    let mut t_col = None;
    // Keyed by PSD id and tile (`<id>.<u>.<v>.<field>` for the tiles of an array).
    let mut psds: BTreeMap<(String, Option<[usize; 2]>), PsdColumns> = BTreeMap::new();
    let mut order: Vec<(String, Option<[usize; 2]>)> = Vec::new();
    for (i, name) in header.iter().enumerate() {
        if name == "t" {
            t_col = Some(i);
            continue;
        }
        let Some((prefix, field)) = name.rsplit_once('.') else {
            return Err(Error::input(
                source,
                "line 1",
                format!("column '{name}' is neither 't' nor '<psd id>.<field>'"),
            ));
        };
        let key = split_tile(prefix, calibration);
        if !psds.contains_key(&key) {
            order.push(key.clone());
        }
        let cols = psds.entry(key).or_default();
        let slot = match field {
            "x" => &mut cols.x,
            "y" => &mut cols.y,
            "sum" => &mut cols.sum,
            "i1" => &mut cols.currents[0],
            "i2" => &mut cols.currents[1],
            "i3" => &mut cols.currents[2],
            "i4" => &mut cols.currents[3],
            _ => {
                return Err(Error::input(
                    source,
                    "line 1",
                    format!("column '{name}': unknown field '{field}' (x, y, sum, i1..i4)"),
                ))
            }
        };
        if slot.replace(i).is_some() {
            return Err(Error::input(
                source,
                "line 1",
                format!("column '{name}' appears twice"),
            ));
        }
    }
    let t_col = t_col.ok_or_else(|| Error::input(source, "line 1", "missing column 't'"))?;
    if psds.is_empty() {
        return Err(Error::input(
            source,
            "line 1",
            "no PSD columns (expected <id>.x and <id>.y)",
        ));
    }
    let mut unknown: Vec<&str> = Vec::new();
    for (id, _) in &order {
        if calibration.psd(id).is_none() && !unknown.contains(&id.as_str()) {
            unknown.push(id);
        }
    }
    if !unknown.is_empty() {
        let known: Vec<&str> = calibration.psds.iter().map(|p| p.id.as_str()).collect();
        return Err(Error::input(
            source,
            "line 1",
            format!("PSD ids {unknown:?} are not in the calibration (which has {known:?})"),
        ));
    }
    check_array_columns(&order, &psds, calibration, source)?;
    enum Kind {
        Volts {
            x: usize,
            y: usize,
            sum: Option<usize>,
        },
        Currents {
            i: [usize; 4],
            half_l: f64,
            range_v: f64,
        },
    }
    let mut kinds = Vec::with_capacity(order.len());
    for key in &order {
        let c = &psds[key];
        let id = column_prefix(key);
        let has_currents = c.currents.iter().any(Option::is_some);
        let kind = match (c.x, c.y, has_currents) {
            (Some(x), Some(y), false) => Kind::Volts { x, y, sum: c.sum },
            (None, None, true) => {
                let Some(i) = c.currents.iter().copied().collect::<Option<Vec<_>>>() else {
                    return Err(Error::input(
                        source,
                        "line 1",
                        format!("PSD '{id}': currents need all of {id}.i1 .. {id}.i4"),
                    ));
                };
                let cal = calibration.psd(&key.0).expect("checked above");
                Kind::Currents {
                    i: [i[0], i[1], i[2], i[3]],
                    half_l: cal.l_mm / 2.0,
                    range_v: cal.range_v,
                }
            }
            (Some(_), None, false) => {
                return Err(Error::input(
                    source,
                    "line 1",
                    format!("PSD '{id}' has {id}.x but no {id}.y column"),
                ))
            }
            (None, Some(_), false) => {
                return Err(Error::input(
                    source,
                    "line 1",
                    format!("PSD '{id}' has {id}.y but no {id}.x column"),
                ))
            }
            _ => {
                return Err(Error::input(
                    source,
                    "line 1",
                    format!(
                    "PSD '{id}': give either {id}.x/{id}.y volts or {id}.i1..i4 currents, not both"
                ),
                ))
            }
        };
        kinds.push(kind);
    }
    let mut t = Vec::new();
    let mut channels: Vec<PsdChannel> = order
        .iter()
        .zip(&kinds)
        .map(|((id, tile), k)| PsdChannel {
            id: id.clone(),
            tile: *tile,
            x: Vec::new(),
            y: Vec::new(),
            sum: match k {
                Kind::Volts { sum: None, .. } => None,
                _ => Some(Vec::new()),
            },
        })
        .collect();
    let mut record = csv::StringRecord::new();
    loop {
        let more = csv.read_record(&mut record).map_err(|e| {
            let line = e.position().map(|p| p.line()).unwrap_or(0);
            Error::input(
                source,
                format!("line {line}"),
                format!("malformed row: {e}"),
            )
        })?;
        if !more {
            break;
        }
        let line = record.position().map(|p| p.line()).unwrap_or(0);
        let cell = |i: usize| -> Result<f64> {
            let text = &record[i];
            let parsed = match text.parse::<f64>() {
                Err(_) if decimal_comma && text.contains(',') => text.replacen(',', ".", 1).parse(),
                r => r,
            };
            let v: f64 = parsed.map_err(|_| {
                Error::input(
                    source,
                    format!("line {line}, column '{}'", &header[i]),
                    format!("cannot parse '{text}' as a number"),
                )
            })?;
            if !v.is_finite() {
                return Err(Error::input(
                    source,
                    format!("line {line}, column '{}'", &header[i]),
                    format!("non-finite value '{text}'"),
                ));
            }
            Ok(v)
        };
        let time = cell(t_col)?;
        if let Some(&prev) = t.last() {
            if time <= prev {
                return Err(Error::input(
                    source,
                    format!("line {line}, column 't'"),
                    format!("time {time} does not increase (previous sample {prev}): duplicated or out-of-order timestamp"),
                ));
            }
        }
        t.push(time);
        for (ch, kind) in channels.iter_mut().zip(&kinds) {
            match *kind {
                Kind::Volts { x, y, sum } => {
                    ch.x.push(cell(x)?);
                    ch.y.push(cell(y)?);
                    if let (Some(s), Some(col)) = (ch.sum.as_mut(), sum) {
                        s.push(cell(col)?);
                    }
                }
                Kind::Currents { i, half_l, range_v } => {
                    let c = [cell(i[0])?, cell(i[1])?, cell(i[2])?, cell(i[3])?];
                    let to_volts = range_v / half_l;
                    ch.x.push(position_from_currents(c[0], c[1], 2.0 * half_l) * to_volts);
                    ch.y.push(position_from_currents(c[2], c[3], 2.0 * half_l) * to_volts);
                    ch.sum
                        .as_mut()
                        .expect("currents give a sum")
                        .push(sum_from_currents(c));
                }
            }
        }
    }
    if t.len() < 2 {
        return Err(Error::input(
            source,
            "rows",
            format!("{} sample(s): a stream needs at least two", t.len()),
        ));
    }
    Ok(PsdStream { t, channels })
}

/// Reads a PSD stream CSV file.
pub fn read_psd_csv_file(path: &Path, calibration: &Calibration) -> Result<PsdStream> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| Error::io(format!("opening {name}"), e))?;
    read_psd_csv(std::io::BufReader::new(file), &name, calibration)
}

/// The PSD id and tile of a column prefix: `<id>` for a PSD, `<id>.<u>.<v>` for tile (u, v)
/// of an array in the calibration (u, v from 1).
fn split_tile(prefix: &str, calibration: &Calibration) -> (String, Option<[usize; 2]>) {
    if calibration.psd(prefix).is_none() {
        if let Some((rest, v)) = prefix.rsplit_once('.') {
            if let Some((id, u)) = rest.rsplit_once('.') {
                if let (Ok(u), Ok(v), Some(cal)) = (u.parse(), v.parse(), calibration.psd(id)) {
                    if cal.is_array() {
                        return (id.to_string(), Some([u, v]));
                    }
                }
            }
        }
    }
    (prefix.to_string(), None)
}

/// The column prefix of a PSD or tile.
fn column_prefix((id, tile): &(String, Option<[usize; 2]>)) -> String {
    match tile {
        None => id.clone(),
        Some([u, v]) => format!("{id}.{u}.{v}"),
    }
}

/// An array's columns: every tile `<id>.<u>.<v>` of its `u x v` once, each with a sum (Eq. 21
/// weights the tiles by their sums); no columns of the array without a tile.
fn check_array_columns(
    order: &[(String, Option<[usize; 2]>)],
    psds: &BTreeMap<(String, Option<[usize; 2]>), PsdColumns>,
    calibration: &Calibration,
    source: &str,
) -> Result<()> {
    let err = |m: String| Err(Error::input(source, "line 1", m));
    for cal in calibration.psds.iter().filter(|c| c.is_array()) {
        let id = &cal.id;
        let [nu, nv] = cal.tiles;
        let mine: Vec<&Option<[usize; 2]>> = order
            .iter()
            .filter(|(i, _)| i == id)
            .map(|(_, t)| t)
            .collect();
        if mine.is_empty() {
            continue;
        }
        if mine.iter().any(|t| t.is_none()) {
            return err(format!(
                "PSD '{id}' is an array of {nu} x {nv} tiles: its columns are {id}.<u>.<v>.x, .y and .sum (or .i1..i4) per tile, u in 1..={nu}, v in 1..={nv}"
            ));
        }
        for &[u, v] in mine.iter().copied().flatten() {
            if !(1..=nu).contains(&u) || !(1..=nv).contains(&v) {
                return err(format!(
                    "columns '{id}.{u}.{v}.*': tile ({u}, {v}) is outside the {nu} x {nv} array '{id}'"
                ));
            }
            let c = &psds[&(id.clone(), Some([u, v]))];
            if c.sum.is_none() && c.currents.iter().all(Option::is_none) {
                return err(format!(
                    "tile '{id}.{u}.{v}' has no '{id}.{u}.{v}.sum' column: Eq. (21) weights each tile by its sum"
                ));
            }
        }
        let missing: Vec<String> = (1..=nv)
            .flat_map(|v| (1..=nu).map(move |u| [u, v]))
            .filter(|t| !mine.contains(&&Some(*t)))
            .map(|[u, v]| format!("{id}.{u}.{v}"))
            .collect();
        if !missing.is_empty() {
            return err(format!(
                "array '{id}' ({nu} x {nv} tiles) has no columns for tiles {missing:?}"
            ));
        }
    }
    Ok(())
}

/// Writes a stream as voltage columns (`t`, `<id>.x`, `<id>.y`, `<id>.sum` where known).
pub fn write_psd_csv<W: Write>(stream: &PsdStream, writer: W) -> Result<()> {
    let io_err = |e: std::io::Error| Error::io("writing PSD CSV", e);
    let mut w = std::io::BufWriter::new(writer);
    let mut header = vec!["t".to_string()];
    for ch in &stream.channels {
        let prefix = column_prefix(&(ch.id.clone(), ch.tile));
        header.push(format!("{prefix}.x"));
        header.push(format!("{prefix}.y"));
        if ch.sum.is_some() {
            header.push(format!("{prefix}.sum"));
        }
    }
    writeln!(w, "{}", header.join(",")).map_err(io_err)?;
    let mut line = String::new();
    for j in 0..stream.len() {
        use std::fmt::Write as _;
        line.clear();
        let _ = write!(line, "{}", stream.t[j]);
        for ch in &stream.channels {
            let _ = write!(line, ",{},{}", ch.x[j], ch.y[j]);
            if let Some(s) = &ch.sum {
                let _ = write!(line, ",{}", s[j]);
            }
        }
        writeln!(w, "{line}").map_err(io_err)?;
    }
    w.flush().map_err(io_err)
}

fn json_err(source: &str, e: serde_json::Error) -> Error {
    Error::input(
        source,
        format!("line {}, column {}", e.line(), e.column()),
        e.to_string(),
    )
}

/// Parses and validates a calibration JSON document.
pub fn parse_calibration(text: &str, source: &str) -> Result<Calibration> {
    let record: CalibrationRecord = serde_json::from_str(text).map_err(|e| json_err(source, e))?;
    Calibration::from_record(&record).map_err(|e| match e {
        Error::Input {
            location, message, ..
        } => Error::Input {
            source_name: source.to_string(),
            location,
            message,
        },
        other => other,
    })
}

/// Refuses a calibration for a frame no image within `limits` can have (the same limits as
/// the image's: `--max-side` and the pixel count), naming the field: a job on it could never
/// get its image.
pub fn check_calibration_size(
    calibration: &Calibration,
    limits: &crate::io::image::ImageLimits,
    source: &str,
) -> Result<()> {
    let (w, h) = (calibration.image.width, calibration.image.height);
    if w > limits.max_side || h > limits.max_side || (w as u64) * (h as u64) > limits.max_pixels {
        return Err(Error::input(
            source,
            "image",
            format!(
                "{w} x {h} pixels exceeds the image limit ({} pixels, {} per side)",
                limits.max_pixels, limits.max_side
            ),
        ));
    }
    Ok(())
}

pub fn read_calibration_file(path: &Path) -> Result<Calibration> {
    let name = path.display().to_string();
    let text =
        std::fs::read_to_string(path).map_err(|e| Error::io(format!("reading {name}"), e))?;
    let calibration = parse_calibration(&text, &name)?;
    check_calibration_size(
        &calibration,
        &crate::io::image::ImageLimits::default(),
        &name,
    )?;
    Ok(calibration)
}

/// The calibration as JSON (pairs where known, and the derived values).
pub fn calibration_to_json(calibration: &Calibration) -> String {
    serde_json::to_string_pretty(&calibration.to_record()).expect("calibration serialises")
}

/// Capture metadata: the exposure window in the stream's time base (default: the whole stream),
/// optionally the window tolerance, and whatever else the camera software records (`extra`:
/// kept, written back out and echoed, never used).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Capture {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_start_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_end_s: Option<f64>,
    /// How far the window may overhang the stream's first or last sample, in seconds
    /// (default: [`window::DEFAULT_TOLERANCE_PERIODS`] median sample periods).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window_tolerance_s: Option<f64>,
    /// Fields this program does not use, as they were given.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// The fields of the capture record this program reads.
pub const CAPTURE_FIELDS: [&str; 3] = ["exposure_start_s", "exposure_end_s", "window_tolerance_s"];

impl Capture {
    /// The exposure window checked against `stream` by the one rule of [`window::resolve_window`]:
    /// the capture's own `window_tolerance_s`, else `setting` (the CLI's or the server's), else
    /// the default. Errors name `source` and the field.
    pub fn exposure_window(
        &self,
        stream: &PsdStream,
        setting: Option<f64>,
        source: &str,
    ) -> Result<window::ResolvedWindow> {
        window::resolve_window(
            &stream.t,
            self.exposure_start_s,
            self.exposure_end_s,
            self.window_tolerance_s.or(setting),
            source,
        )
    }

    /// One warning per field this program does not use (with a suggestion for a likely typo).
    pub fn warnings(&self) -> Vec<String> {
        unused_field_warnings("capture", &self.extra, &CAPTURE_FIELDS)
    }
}

/// Warnings for `extra` fields of the record `what`: each is kept as given and not used; one
/// close to a field of `known` (by edit distance, or a prefix of it) gets a "did you mean".
pub fn unused_field_warnings(
    what: &str,
    extra: &serde_json::Map<String, serde_json::Value>,
    known: &[&str],
) -> Vec<String> {
    extra
        .keys()
        .map(|key| {
            let lower = key.to_ascii_lowercase();
            let close = known.iter().copied().find(|k| {
                let k = k.to_ascii_lowercase();
                strsim::normalized_damerau_levenshtein(&lower, &k) >= 0.75
                    || (lower.len() >= 4 && k.starts_with(lower.as_str()))
            });
            match close {
                Some(k) => format!(
                    "{what}: field '{key}' is not used (kept as given); did you mean '{k}'?"
                ),
                None => format!("{what}: field '{key}' is not used (kept as given)"),
            }
        })
        .collect()
}

pub fn parse_capture(text: &str, source: &str) -> Result<Capture> {
    let capture: Capture = serde_json::from_str(text).map_err(|e| json_err(source, e))?;
    for (field, v) in [
        ("exposure_start_s", capture.exposure_start_s),
        ("exposure_end_s", capture.exposure_end_s),
    ] {
        if v.is_some_and(|v| !v.is_finite()) {
            return Err(Error::input(source, field, "must be finite"));
        }
    }
    if let Some(v) = capture.window_tolerance_s {
        window::check_tolerance(v).map_err(|m| Error::input(source, "window_tolerance_s", m))?;
    }
    Ok(capture)
}

pub fn read_capture_file(path: &Path) -> Result<Capture> {
    let name = path.display().to_string();
    let text =
        std::fs::read_to_string(path).map_err(|e| Error::io(format!("reading {name}"), e))?;
    parse_capture(&text, &name)
}

pub fn capture_to_json(capture: &Capture) -> String {
    serde_json::to_string_pretty(capture).expect("capture serialises")
}

/// `psf_grid.json`: the grid's geometry beside `psf_grid.npy`, plus whatever the producer
/// records (`extra`: model, counts of invalid samples and fallbacks, derived calibration).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PsfGridMeta {
    pub width: usize,
    pub height: usize,
    pub grid_x: Vec<f64>,
    pub grid_y: Vec<f64>,
    pub k: usize,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// Writes `dir/psf_grid.npy` and `dir/psf_grid.json`.
pub fn write_psf_grid(
    grid: &PsfGrid,
    dir: &Path,
    extra: serde_json::Map<String, serde_json::Value>,
) -> Result<()> {
    use npyz::WriterBuilder;
    std::fs::create_dir_all(dir)
        .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
    let npy_path = dir.join("psf_grid.npy");
    let io_err = |e: std::io::Error| Error::io(format!("writing {}", npy_path.display()), e);
    let file = std::io::BufWriter::new(std::fs::File::create(&npy_path).map_err(io_err)?);
    let shape = [
        grid.gy() as u64,
        grid.gx() as u64,
        grid.k as u64,
        grid.k as u64,
    ];
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(file)
        .begin_nd()
        .map_err(io_err)?;
    writer
        .extend(grid.kernels.iter().copied())
        .map_err(io_err)?;
    writer.finish().map_err(io_err)?;
    let meta = PsfGridMeta {
        width: grid.width,
        height: grid.height,
        grid_x: grid.grid_x.clone(),
        grid_y: grid.grid_y.clone(),
        k: grid.k,
        extra,
    };
    let json_path = dir.join("psf_grid.json");
    std::fs::write(
        &json_path,
        serde_json::to_string_pretty(&meta).expect("meta serialises"),
    )
    .map_err(|e| Error::io(format!("writing {}", json_path.display()), e))
}

/// Reads a PSF grid written by [`write_psf_grid`] (or by numpy with the same layout).
pub fn read_psf_grid(dir: &Path) -> Result<(PsfGrid, PsfGridMeta)> {
    let json_path = dir.join("psf_grid.json");
    let json_name = json_path.display().to_string();
    let text = std::fs::read_to_string(&json_path)
        .map_err(|e| Error::io(format!("reading {json_name}"), e))?;
    let meta: PsfGridMeta = serde_json::from_str(&text).map_err(|e| json_err(&json_name, e))?;
    let npy_path = dir.join("psf_grid.npy");
    let npy_name = npy_path.display().to_string();
    let bytes =
        std::fs::read(&npy_path).map_err(|e| Error::io(format!("reading {npy_name}"), e))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .map_err(|e| Error::input(&npy_name, "header", e.to_string()))?;
    let expect = [
        meta.grid_y.len() as u64,
        meta.grid_x.len() as u64,
        meta.k as u64,
        meta.k as u64,
    ];
    if npy.shape() != expect {
        return Err(Error::input(
            &npy_name,
            "shape",
            format!(
                "{:?} does not match psf_grid.json ({expect:?})",
                npy.shape()
            ),
        ));
    }
    if meta.k.is_multiple_of(2) {
        return Err(Error::input(&json_name, "k", "kernel size must be odd"));
    }
    let kernels: Vec<f32> = npy
        .into_vec()
        .map_err(|e| Error::input(&npy_name, "data", format!("expected float32: {e}")))?;
    if let Some(i) = kernels.iter().position(|v| !v.is_finite()) {
        return Err(Error::input(
            &npy_name,
            format!("element {i}"),
            "non-finite value",
        ));
    }
    let grid = PsfGrid {
        width: meta.width,
        height: meta.height,
        grid_x: meta.grid_x.clone(),
        grid_y: meta.grid_y.clone(),
        k: meta.k,
        kernels,
    };
    Ok((grid, meta))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::calibration::{CalibrationRecord, ImageSize, PsdRecord};

    fn calibration() -> Calibration {
        Calibration::from_record(&CalibrationRecord {
            image: ImageSize {
                width: 10,
                height: 10,
            },
            psds: vec![PsdRecord {
                id: "a".into(),
                scale_px_per_v: Some(2.0),
                theta_rad: Some(0.0),
                center_px: Some([5.0, 5.0]),
                ..Default::default()
            }],
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn semicolon_and_tab_separated_streams_read_as_the_comma_separated_one() {
        let cal = calibration();
        let comma = "# logger v2\nt,a.x,a.y\n0,0.25,-1.5\n0.001,0.5,-1.25\n";
        let semicolon = "# logger v2\nt;a.x;a.y\n0;0,25;-1,5\n0,001;0,5;-1,25\n";
        let tab = "t\ta.x\ta.y\n0\t0.25\t-1.5\n0.001\t0.5\t-1.25\n";
        let want = read_psd_csv(comma.as_bytes(), "c.csv", &cal).unwrap();
        assert_eq!(want.t, vec![0.0, 0.001]);
        assert_eq!(want.channels[0].x, vec![0.25, 0.5]);
        for text in [semicolon, tab] {
            assert_eq!(read_psd_csv(text.as_bytes(), "s.csv", &cal).unwrap(), want);
        }
        // Errors still name line and column.
        let bad = "t;a.x;a.y\n0;0,25;-1,5\n0,001;x;-1,25\n";
        let msg = read_psd_csv(bad.as_bytes(), "s.csv", &cal)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("line 3, column 'a.x'"), "{msg}");
    }

    #[test]
    fn extra_capture_fields_are_kept_written_back_and_named_with_suggestions() {
        let text = r#"{"exposure_start_s": 0.0, "exposure_end": 2.0, "camera_serial": "A-17",
                       "reference": "frame 12", "gps": {"lat": 47.1, "lon": 8.5}}"#;
        let capture = parse_capture(text, "capture.json").unwrap();
        assert_eq!(capture.exposure_start_s, Some(0.0));
        assert_eq!(capture.exposure_end_s, None);
        assert_eq!(capture.extra["gps"]["lon"], 8.5);
        let warnings = capture.warnings();
        assert_eq!(warnings.len(), 4, "{warnings:?}");
        let typo = warnings
            .iter()
            .find(|w| w.contains("'exposure_end'"))
            .unwrap();
        assert!(typo.contains("did you mean 'exposure_end_s'?"), "{typo}");
        for plain in ["camera_serial", "reference", "gps"] {
            let w = warnings
                .iter()
                .find(|w| w.contains(&format!("'{plain}'")))
                .unwrap();
            assert!(!w.contains("did you mean"), "{w}");
        }
        let back = parse_capture(&capture_to_json(&capture), "again").unwrap();
        assert_eq!(back, capture);
        let msg = parse_capture(r#"{"window_tolerance_s": -1}"#, "c.json")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("c.json: window_tolerance_s"), "{msg}");
    }

    #[test]
    fn extra_calibration_fields_are_kept_at_the_top_and_per_psd() {
        let text = r#"{"image": {"width": 10, "height": 10}, "rig": "B2", "operator": "kim",
            "psds": [{"id": "a", "scale_px_per_v": 2, "theta_rad": 0, "center_px": [5, 5],
                      "temperature_c": 21.5, "theta": 0.1}]}"#;
        let cal = parse_calibration(text, "cal.json").unwrap();
        assert_eq!(cal.extra["rig"], "B2");
        assert_eq!(cal.psds[0].extra["temperature_c"], 21.5);
        let warnings = cal.warnings();
        assert_eq!(warnings.len(), 4, "{warnings:?}");
        assert!(warnings
            .iter()
            .any(|w| w.contains("psds[id=a]") && w.contains("did you mean 'theta_rad'?")));
        let back = parse_calibration(&calibration_to_json(&cal), "again").unwrap();
        assert_eq!(back, cal);
    }
}
