//! The OGC processes the service offers and their inputs: `psf` (motion and PSF grid) and the
//! restorations `restore-tv`, `restore-lr`, `restore-lr-pixel`. One table of inputs serves both
//! the process descriptions (`GET /processes/{id}`) and the validation of an execute request, so
//! what is described is what is accepted.

use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};

use super::problem::Problem;
use crate::motion::{Composition, MotionModel};
use crate::operator::Boundary;
use crate::pipeline::{Method, PsfOptions, RestoreOptions, DEFAULT_GRID};
use crate::presets::Quality;

/// Largest PSF grid per side a job may ask for.
pub const MAX_GRID: usize = 64;

/// A process the service runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcessId {
    Psf,
    RestoreTv,
    RestoreLr,
    RestoreLrPixel,
}

impl ProcessId {
    pub const ALL: [ProcessId; 4] = [
        ProcessId::Psf,
        ProcessId::RestoreTv,
        ProcessId::RestoreLr,
        ProcessId::RestoreLrPixel,
    ];

    pub fn id(self) -> &'static str {
        match self {
            ProcessId::Psf => "psf",
            ProcessId::RestoreTv => "restore-tv",
            ProcessId::RestoreLr => "restore-lr",
            ProcessId::RestoreLrPixel => "restore-lr-pixel",
        }
    }

    pub fn parse(id: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.id() == id)
    }

    pub fn title(self) -> &'static str {
        match self {
            ProcessId::Psf => "Spatially-variant PSF grid from the PSD stream",
            ProcessId::RestoreTv => "Restoration with total-variation regularisation (Eq. 7-8)",
            ProcessId::RestoreLr => {
                "Lucy-Richardson restoration with the interpolated PSF grid (Eq. 20)"
            }
            ProcessId::RestoreLrPixel => "Lucy-Richardson restoration with a PSF at every pixel",
        }
    }

    fn description(self) -> &'static str {
        match self {
            ProcessId::Psf => {
                "Fits the platform motion of one capture from its PSD stream and calibration and \
                 rasterises the PSF on a G x G grid (section 4 and 6). Outputs the grid (.npy and \
                 .json) and an overlay PNG of the PSFs over the blurred image."
            }
            _ => {
                "Computes the PSF grid of one capture, then restores the blurred image with the \
                 spatially-variant operator. Outputs the restored image, the PSF grid, the overlay \
                 and the solver report."
            }
        }
    }

    pub fn is_restoration(self) -> bool {
        self != ProcessId::Psf
    }

    /// The restoration method, for the restoration processes.
    pub fn method(self) -> Option<Method> {
        match self {
            ProcessId::Psf => None,
            ProcessId::RestoreTv => Some(Method::Tv),
            ProcessId::RestoreLr => Some(Method::Lr),
            ProcessId::RestoreLrPixel => Some(Method::LrPixel),
        }
    }

    /// The outputs: name, media type, title.
    pub fn outputs(self) -> &'static [(&'static str, &'static str, &'static str)] {
        const PSF: &[(&str, &str, &str)] = &[
            (
                "psf_grid.npy",
                "application/x-npy",
                "PSF kernels, float32 (Gy, Gx, k, k)",
            ),
            (
                "psf_grid.json",
                "application/json",
                "grid geometry, motion report and calibration",
            ),
            (
                "psf_overlay.png",
                "image/png",
                "the grid PSFs drawn over the blurred image",
            ),
        ];
        const RESTORE: &[(&str, &str, &str)] = &[
            ("restored.tiff", "image/tiff", "the restored image"),
            (
                "psf_grid.npy",
                "application/x-npy",
                "PSF kernels, float32 (Gy, Gx, k, k)",
            ),
            (
                "psf_grid.json",
                "application/json",
                "grid geometry, motion report and calibration",
            ),
            (
                "psf_overlay.png",
                "image/png",
                "the grid PSFs drawn over the blurred image",
            ),
            (
                "report.json",
                "application/json",
                "solver report: iterations, residuals, timings",
            ),
        ];
        if self.is_restoration() {
            RESTORE
        } else {
            PSF
        }
    }
}

/// One input of a process: name, title, JSON schema.
fn input_table(process: ProcessId) -> Vec<(&'static str, &'static str, Value)> {
    let mut inputs = vec![
        (
            "capture",
            "Id of the capture (POST /captures) to process",
            json!({"type": "string"}),
        ),
        (
            "grid",
            "PSF grid points per side (G x G PSFs, Eq. 9-11)",
            json!({"type": "integer", "minimum": 1, "maximum": MAX_GRID, "default": DEFAULT_GRID}),
        ),
        (
            "model",
            "Per-instant motion model (section 4)",
            json!({"type": "string", "enum": ["affine", "rigid", "similarity"], "default": "affine"}),
        ),
        (
            "composition",
            "direct: fit each instant against exposure start; recursive: compose consecutive fits",
            json!({"type": "string", "enum": ["direct", "recursive"], "default": "direct"}),
        ),
    ];
    if process == ProcessId::RestoreTv {
        // The presets are TV configurations: the front of `bench accuracy` is TV throughout.
        inputs.push((
            "quality",
            "Quality preset, a measured point of the accuracy-vs-time front (docs/accuracy-vs-time.md): sets grid and iterations; the job status states its expected time",
            json!({"type": "string", "enum": Quality::ALL.map(Quality::as_str)}),
        ));
    }
    if process.is_restoration() {
        inputs.push((
            "options",
            "Solver options of the restoration (iterations, regularisation weight, ...)",
            json!({"type": "object"}),
        ));
    }
    inputs
}

/// Validated inputs of a job, as stored in its row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobInputs {
    pub capture: String,
    pub psf: PsfOptions,
    /// Solver options of a restoration (passed on to the restoration stage).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restore: Option<Map<String, Value>>,
    /// The preset that chose the grid and iterations.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quality: Option<Quality>,
    /// The preset's expected wall time for the capture's frame (see [`crate::presets`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expected_seconds: Option<f64>,
}

fn input_problem(name: &str, detail: impl Into<String>) -> Problem {
    Problem::bad_request("invalid-input", detail).at("inputs", name)
}

fn enum_input<T: serde::de::DeserializeOwned>(
    name: &str,
    v: &Value,
    allowed: &str,
) -> Result<T, Problem> {
    serde_json::from_value(v.clone()).map_err(|_| {
        input_problem(
            name,
            format!("inputs.{name} must be one of {allowed}, not {v}"),
        )
    })
}

/// Checks an execute request's `inputs` against the process's table.
pub fn parse_inputs(process: ProcessId, inputs: &Map<String, Value>) -> Result<JobInputs, Problem> {
    let table = input_table(process);
    if let Some(unknown) = inputs
        .keys()
        .find(|k| !table.iter().any(|(n, _, _)| n == k))
    {
        let known: Vec<&str> = table.iter().map(|(n, _, _)| *n).collect();
        return Err(input_problem(
            unknown,
            format!(
                "process '{}' has no input '{unknown}' (inputs: {known:?})",
                process.id()
            ),
        ));
    }
    let capture = match inputs.get("capture") {
        Some(Value::String(s)) if !s.is_empty() => s.clone(),
        Some(other) => {
            return Err(input_problem(
                "capture",
                format!("inputs.capture must be a capture id string, not {other}"),
            ))
        }
        None => return Err(input_problem("capture", "inputs.capture is required")),
    };
    let mut psf = PsfOptions::default();
    if let Some(v) = inputs.get("grid") {
        psf.grid = v
            .as_u64()
            .filter(|g| (1..=MAX_GRID as u64).contains(g))
            .ok_or_else(|| {
                input_problem(
                    "grid",
                    format!("inputs.grid must be an integer in 1..={MAX_GRID}, not {v}"),
                )
            })? as usize;
    }
    if let Some(v) = inputs.get("model") {
        psf.model = enum_input::<MotionModel>("model", v, "affine, rigid, similarity")?;
    }
    if let Some(v) = inputs.get("composition") {
        psf.composition = enum_input::<Composition>("composition", v, "direct, recursive")?;
    }
    let restore = match inputs.get("options") {
        None => process.is_restoration().then(Map::new),
        Some(Value::Object(o)) => Some(o.clone()),
        Some(other) => {
            return Err(input_problem(
                "options",
                format!("inputs.options must be an object, not {other}"),
            ))
        }
    };
    let mut restore = restore;
    let quality = match inputs.get("quality") {
        None => None,
        Some(v) => Some(enum_input::<Quality>("quality", v, "fast, balanced, best")?),
    };
    if let Some(q) = quality {
        let preset = q.preset();
        if inputs.contains_key("grid") {
            return Err(input_problem(
                "grid",
                "inputs.quality chooses the grid: give inputs.grid or inputs.quality, not both",
            ));
        }
        let options = restore.get_or_insert_with(Map::new);
        if options.contains_key("iterations") {
            return Err(input_problem(
                "options.iterations",
                "inputs.quality chooses the iterations: give inputs.options.iterations or inputs.quality, not both",
            ));
        }
        psf.grid = preset.grid;
        options.insert("iterations".into(), preset.iterations.into());
    }
    if let Some(options) = &restore {
        restore_options(process, options)?;
    }
    Ok(JobInputs {
        capture,
        psf,
        restore,
        quality,
        expected_seconds: None,
    })
}

/// The `options` input of a restoration process.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RestoreInputs {
    iterations: Option<usize>,
    lambda: Option<f64>,
    boundary: Option<Boundary>,
    tile: Option<usize>,
}

/// The solver options of restoration `process` from its `options` input, validated.
pub fn restore_options(
    process: ProcessId,
    options: &Map<String, Value>,
) -> Result<RestoreOptions, Problem> {
    let given: RestoreInputs = serde_json::from_value(Value::Object(options.clone())).map_err(|e| {
        input_problem(
            "options",
            format!("inputs.options: {e} (known: iterations, lambda, boundary enlarged|frame, tile)"),
        )
    })?;
    if given.iterations == Some(0) {
        return Err(input_problem(
            "options.iterations",
            "inputs.options.iterations must be at least 1",
        ));
    }
    if given.tile == Some(0) {
        return Err(input_problem(
            "options.tile",
            "inputs.options.tile must be at least 1",
        ));
    }
    if let Some(l) = given.lambda {
        if !(l.is_finite() && l >= 0.0) {
            return Err(input_problem(
                "options.lambda",
                format!("inputs.options.lambda must be finite and non-negative, not {l}"),
            ));
        }
    }
    let defaults = RestoreOptions::default();
    Ok(RestoreOptions {
        method: process.method().unwrap_or_default(),
        iterations: given.iterations,
        lambda: given.lambda,
        boundary: given.boundary.unwrap_or(defaults.boundary),
        tile: given.tile.unwrap_or(defaults.tile),
        ..defaults
    })
}

/// The summary in `GET /processes`.
pub fn summary(process: ProcessId) -> Value {
    json!({
        "id": process.id(),
        "title": process.title(),
        "version": env!("CARGO_PKG_VERSION"),
        "jobControlOptions": ["async-execute", "dismiss"],
        "outputTransmission": ["reference"],
        "links": [
            {"href": format!("/processes/{}", process.id()), "rel": "self", "type": "application/json", "title": "process description"},
            {"href": format!("/processes/{}/execution", process.id()), "rel": "http://www.opengis.net/def/rel/ogc/1.0/execute", "title": "execute"}
        ]
    })
}

/// The full description in `GET /processes/{id}`.
pub fn description(process: ProcessId) -> Value {
    let mut d = summary(process);
    let inputs: Map<String, Value> = input_table(process)
        .into_iter()
        .map(|(name, title, schema)| {
            let min = if name == "capture" { 1 } else { 0 };
            (
                name.to_string(),
                json!({"title": title, "schema": schema, "minOccurs": min, "maxOccurs": 1}),
            )
        })
        .collect();
    let outputs: Map<String, Value> = process
        .outputs()
        .iter()
        .map(|(name, media, title)| {
            (
                name.to_string(),
                json!({"title": title, "schema": {"type": "string", "contentMediaType": media}}),
            )
        })
        .collect();
    let obj = d.as_object_mut().expect("summary is an object");
    obj.insert("description".into(), process.description().into());
    obj.insert("inputs".into(), inputs.into());
    obj.insert("outputs".into(), outputs.into());
    d
}
