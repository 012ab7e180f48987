//! The OGC processes the service offers, what they take and what they give: `psf` (motion and
//! PSF grid) and the restorations `restore-tv`, `restore-lr`, `restore-lr-pixel`,
//! `restore-tv-pixel`.
//!
//! A process's inputs are groups of typed fields: the capture, the PSF choices and, for the
//! restorations, the restoration choices ([`PsfChoices`], [`RestoreChoices`]: the flags of
//! `svdeblur restore`, under the same names), the earlier nested `options` form of those, and
//! for `restore-tv` the quality preset. The same types give the schemas of the process
//! descriptions (`GET /processes/{id}`) and of the OpenAPI document and read an execute
//! request, so what is described is what is accepted, and no input or enum name is written
//! twice; [`Choices::resolve`] applies the preset and the bounds, as for the CLI.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};
use utoipa::openapi::schema::{ObjectBuilder, Schema};
use utoipa::openapi::RefOr;
use utoipa::{PartialSchema, ToSchema};

use super::problem::Problem;
use crate::io::image::SampleDepth;
use crate::pipeline::choices::{
    Choices, Invalid, PsfChoices, RestoreChoices, EXCLUSIVE, MAX_RL_ITERATIONS, MAX_TV_ITERATIONS,
};
use crate::pipeline::outputs::{self, OutputFile};
use crate::pipeline::{Method, PsfOptions, RestoreOptions};
use crate::presets::Quality;

/// A process the service runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ProcessId {
    Psf,
    RestoreTv,
    RestoreLr,
    RestoreLrPixel,
    RestoreTvPixel,
}

impl ProcessId {
    pub const ALL: [ProcessId; 5] = [
        ProcessId::Psf,
        ProcessId::RestoreTv,
        ProcessId::RestoreLr,
        ProcessId::RestoreLrPixel,
        ProcessId::RestoreTvPixel,
    ];

    pub fn id(self) -> &'static str {
        match self {
            ProcessId::Psf => "psf",
            ProcessId::RestoreTv => "restore-tv",
            ProcessId::RestoreLr => "restore-lr",
            ProcessId::RestoreLrPixel => "restore-lr-pixel",
            ProcessId::RestoreTvPixel => "restore-tv-pixel",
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
            ProcessId::RestoreTvPixel => {
                "Restoration with total-variation regularisation and a PSF at every pixel"
            }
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
            ProcessId::RestoreTvPixel => Some(Method::TvPixel),
        }
    }

    /// The output files, as the outputs step names them.
    pub fn outputs(self) -> &'static [OutputFile] {
        const PSF: &[OutputFile] = &[
            outputs::PSF_GRID_NPY,
            outputs::PSF_GRID_JSON,
            outputs::PSF_OVERLAY,
        ];
        const RESTORE: &[OutputFile] = &[
            outputs::RESTORED,
            outputs::PSF_GRID_NPY,
            outputs::PSF_GRID_JSON,
            outputs::PSF_OVERLAY,
            outputs::REPORT,
        ];
        if self.is_restoration() {
            RESTORE
        } else {
            PSF
        }
    }

    /// The groups of inputs the process takes, each as its schema.
    fn input_groups(self) -> Vec<RefOr<Schema>> {
        let mut groups = vec![CaptureInput::schema(), PsfChoices::schema()];
        if self.is_restoration() {
            groups.push(RestoreChoices::schema());
            groups.push(OptionsInput::schema());
        }
        // The presets are TV configurations: the front of `bench accuracy` is TV throughout.
        if self == ProcessId::RestoreTv {
            groups.push(QualityInput::schema());
        }
        groups
    }
}

/// The capture every process works on: a stored one (`capture`), or its files given in the
/// request (`image`, `psd`, `calibration`, optional `meta`), which the service fetches or reads,
/// validates as an upload and stores as a capture of the station before it queues the job.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct CaptureInput {
    /// Id of a capture stored by POST /captures; or give image, psd and calibration instead.
    #[serde(default)]
    #[schema(min_length = 1)]
    capture: Option<String>,
    /// The blurred image by reference (PNG or TIFF, at most --max-image-bytes), instead of
    /// `capture`.
    #[serde(default)]
    #[schema(inline)]
    image: Option<Reference>,
    /// The PSD stream CSV by reference (at most --max-psd-bytes), instead of `capture`.
    #[serde(default)]
    #[schema(inline)]
    psd: Option<Reference>,
    /// The calibration of `image`: the id of a stored one (POST /calibrations), a reference to
    /// its JSON, or the JSON inline; instead of `capture`.
    #[serde(default)]
    #[schema(inline)]
    calibration: Option<CalibrationInput>,
    /// The capture metadata (exposure window, tolerance, tags: the upload's `meta` without
    /// `calibration_id`), inline or by reference; optional, with `image`.
    #[serde(default)]
    #[schema(inline)]
    meta: Option<JsonInput>,
}

/// An input by reference (an OGC qualified input): the service fetches `href`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    /// An http or https URL the service can reach (see the fetch rules in the README).
    pub href: String,
    /// The media type, if the client states one (informative: the content decides).
    #[serde(default, rename = "type", skip_serializing_if = "Option::is_none")]
    pub media_type: Option<String>,
    /// Accepted as an OGC link carries it, and ignored.
    #[serde(default, skip_serializing)]
    pub rel: Option<String>,
    /// Accepted as an OGC link carries it, and ignored.
    #[serde(default, skip_serializing)]
    pub title: Option<String>,
    /// Accepted as an OGC link carries it, and ignored.
    #[serde(default, skip_serializing)]
    pub hreflang: Option<String>,
}

/// A JSON input given inline (an OGC qualified value).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields, rename_all = "camelCase")]
pub struct InlineJson {
    /// The JSON document itself.
    #[schema(value_type = Object)]
    pub value: Value,
    /// `application/json` if given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(pattern = "^application/json$")]
    pub media_type: Option<String>,
}

/// A JSON input, by reference or inline.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(untagged)]
pub enum JsonInput {
    Reference(#[schema(inline)] Reference),
    Inline(#[schema(inline)] InlineJson),
}

/// The calibration input: a stored calibration's id, or the JSON by reference or inline.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(untagged)]
pub enum CalibrationInput {
    Stored(String),
    Json(#[schema(inline)] JsonInput),
}

/// Reads `{"href": ...}` or `{"value": ..., "mediaType": ...}`, saying which form was meant.
fn json_input<E: serde::de::Error>(value: Value, forms: &str) -> Result<JsonInput, E> {
    let reading = |r: Result<JsonInput, serde_json::Error>| r.map_err(E::custom);
    match &value {
        Value::Object(o) if o.contains_key("href") => {
            reading(serde_json::from_value::<Reference>(value).map(JsonInput::Reference))
        }
        Value::Object(o) if o.contains_key("value") => {
            let inline: InlineJson = serde_json::from_value(value).map_err(E::custom)?;
            match inline.media_type.as_deref() {
                None | Some("application/json") => Ok(JsonInput::Inline(inline)),
                Some(other) => Err(E::custom(format!(
                    "mediaType must be application/json, not '{other}'"
                ))),
            }
        }
        other => Err(E::custom(format!("expected {forms}, not {other}"))),
    }
}

impl<'de> Deserialize<'de> for JsonInput {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        json_input(
            Value::deserialize(d)?,
            r#"{"href": "https://..."} or {"value": {...}, "mediaType": "application/json"}"#,
        )
    }
}

impl<'de> Deserialize<'de> for CalibrationInput {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match Value::deserialize(d)? {
            Value::String(id) if id.is_empty() => Err(serde::de::Error::custom(
                "a calibration id, not empty",
            )),
            Value::String(id) => Ok(CalibrationInput::Stored(id)),
            other => json_input(
                other,
                r#"a calibration id, {"href": "https://..."} or {"value": {...}, "mediaType": "application/json"}"#,
            )
            .map(CalibrationInput::Json),
        }
    }
}

/// A capture given in the execute request, to fetch and store before the job is queued.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GivenCapture {
    pub image: Reference,
    pub psd: Reference,
    pub calibration: CalibrationInput,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub meta: Option<JsonInput>,
}

/// Where an execute request's capture is.
#[derive(Debug, Clone, PartialEq)]
pub enum CaptureSource {
    /// Stored before (`capture`): its id.
    Stored(String),
    /// In the request itself.
    Given(Box<GivenCapture>),
}

/// Reads the capture inputs: exactly one of `capture` and `image` + `psd` + `calibration`.
fn capture_source(inputs: &Map<String, Value>) -> Result<CaptureSource, Problem> {
    const BOTH: &str = "give inputs.capture (a stored capture) or inputs.image, inputs.psd and \
         inputs.calibration (and optionally inputs.meta), not both";
    let group: CaptureInput = read_group(inputs, "")?;
    let given = [
        ("image", group.image.is_some()),
        ("psd", group.psd.is_some()),
        ("calibration", group.calibration.is_some()),
        ("meta", group.meta.is_some()),
    ];
    match group.capture {
        Some(_) if given.iter().any(|(_, g)| *g) => {
            let with = given.iter().find(|(_, g)| *g).expect("one is given").0;
            Err(input_problem(with, BOTH))
        }
        Some(id) if id.is_empty() => Err(input_problem(
            "capture",
            "inputs.capture must be a capture id, not empty",
        )),
        Some(id) => Ok(CaptureSource::Stored(id)),
        None => match (group.image, group.psd, group.calibration) {
            (Some(image), Some(psd), Some(calibration)) => {
                Ok(CaptureSource::Given(Box::new(GivenCapture {
                    image,
                    psd,
                    calibration,
                    meta: group.meta,
                })))
            }
            (None, None, None) if group.meta.is_none() => Err(input_problem(
                "capture",
                "inputs.capture is required (or inputs.image, inputs.psd and inputs.calibration)",
            )),
            (image, psd, calibration) => {
                let missing: Vec<&str> = [
                    ("image", image.is_none()),
                    ("psd", psd.is_none()),
                    ("calibration", calibration.is_none()),
                ]
                .iter()
                .filter(|(_, m)| *m)
                .map(|(n, _)| *n)
                .collect();
                Err(input_problem(
                    missing[0],
                    format!(
                        "inputs.{} missing: a capture given in the request needs inputs.image, \
                         inputs.psd and inputs.calibration (or give inputs.capture instead)",
                        missing.join(", inputs.")
                    ),
                ))
            }
        },
    }
}

/// The quality preset input of `restore-tv`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct QualityInput {
    /// Quality preset, a measured point of the accuracy-vs-time front
    /// (docs/accuracy-vs-time.md): sets grid and iterations; the job status states its
    /// expected time.
    #[serde(default)]
    #[schema(inline)]
    quality: Option<Quality>,
}

/// The restoration choices nested under `options`, as earlier clients send them.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct OptionsInput {
    /// The restoration's inputs nested in one object, as earlier clients send them; each may
    /// be given here or as an input of its own, not both.
    #[serde(default)]
    #[schema(inline)]
    options: Option<RestoreChoices>,
}

/// Validated inputs of a job, as stored in its row (see `store::codec`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JobInputs {
    pub capture: String,
    pub psf: PsfOptions,
    /// The restoration's options (restorations only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub restore: Option<RestoreOptions>,
    /// The restored image's depth; `None`: the input's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth: Option<SampleDepth>,
    /// The preset that chose the grid and iterations.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quality: Option<Quality>,
    /// The preset's expected wall time for the capture's frame (see [`crate::presets`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expected_seconds: Option<f64>,
}

/// Refuses a job whose memory estimate on the capture's `width` x `height` x `channels` frame
/// is over the limit the CLI is held to too (`pipeline::budget`), naming the input that drives
/// it (`grid`, or `capture` for the frame), before it is queued.
pub fn check_budget(
    inputs: &JobInputs,
    width: usize,
    height: usize,
    channels: usize,
) -> Result<(), Problem> {
    crate::pipeline::budget::check_frame(
        width,
        height,
        channels,
        inputs.psf.least_grid(),
        inputs.restore.as_ref(),
    )
    .map_err(|e| {
        let field = if e.field == "grid" { "grid" } else { "capture" };
        input_problem(field, format!("inputs.{field}: {}", e.message))
    })
}

fn input_problem(location: &str, detail: impl Into<String>) -> Problem {
    Problem::bad_request("invalid-input", detail).at("inputs", location)
}

/// The property names of an object schema (empty for anything else).
fn property_names(schema: &RefOr<Schema>) -> Vec<String> {
    match schema {
        RefOr::T(Schema::Object(o)) => o.properties.keys().cloned().collect(),
        _ => Vec::new(),
    }
}

/// Reads the group `T` from the inputs among `names`, naming the input that is wrong.
fn read_group<T: DeserializeOwned + PartialSchema>(
    inputs: &Map<String, Value>,
    prefix: &str,
) -> Result<T, Problem> {
    let names = property_names(&T::schema());
    let given: Map<String, Value> = inputs
        .iter()
        .filter(|(k, _)| names.contains(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    serde_path_to_error::deserialize(Value::Object(given)).map_err(|e| {
        let path = e.path().to_string();
        let at = match (prefix, path.as_str()) {
            (_, ".") => prefix.trim_end_matches('.').to_string(),
            (p, path) => format!("{p}{path}"),
        };
        let named = if at.is_empty() {
            "inputs".to_string()
        } else {
            format!("inputs.{at}")
        };
        input_problem(&at, format!("{named}: {}", e.inner()))
    })
}

/// The problem for a choice `resolve` refused; `nested` choices came from `options`.
fn invalid_problem(e: Invalid, nested: &[String]) -> Problem {
    let at = if nested.iter().any(|n| n == e.field) {
        format!("options.{}", e.field)
    } else {
        e.field.to_string()
    };
    input_problem(&at, format!("inputs.{at} {}", e.message))
}

/// The given fields of a group (what serialises: choices left out are absent).
fn given_fields(value: &impl Serialize) -> Map<String, Value> {
    match serde_json::to_value(value) {
        Ok(Value::Object(m)) => m,
        _ => Map::new(),
    }
}

/// The inputs with every number that has no fractional part written as an integer: JSON
/// Schema counts `10.0` as an integer, so an integer input takes it (a real one takes either).
fn integral_numbers(inputs: &Map<String, Value>) -> Map<String, Value> {
    fn walk(v: &Value) -> Value {
        match v {
            Value::Number(n) if !n.is_i64() && !n.is_u64() => match n.as_f64() {
                Some(f) if f.fract() == 0.0 && f.abs() < 9.0e15 => Value::from(f as i64),
                _ => v.clone(),
            },
            Value::Object(m) => {
                Value::Object(m.iter().map(|(k, v)| (k.clone(), walk(v))).collect())
            }
            Value::Array(a) => Value::Array(a.iter().map(walk).collect()),
            _ => v.clone(),
        }
    }
    inputs.iter().map(|(k, v)| (k.clone(), walk(v))).collect()
}

/// Checks an execute request's `inputs` against the process and resolves them; with a capture
/// given in the request, [`JobInputs::capture`] is empty until it is stored.
pub fn parse_inputs(
    process: ProcessId,
    inputs: &Map<String, Value>,
) -> Result<(JobInputs, CaptureSource), Problem> {
    let inputs = &integral_numbers(inputs);
    let known: Vec<String> = process
        .input_groups()
        .iter()
        .flat_map(property_names)
        .collect();
    if let Some(unknown) = inputs.keys().find(|k| !known.contains(k)) {
        return Err(input_problem(
            unknown,
            format!(
                "process '{}' has no input '{unknown}' (inputs: {known:?})",
                process.id()
            ),
        ));
    }
    let source = capture_source(inputs)?;
    let capture = match &source {
        CaptureSource::Stored(id) => id.clone(),
        CaptureSource::Given(_) => String::new(),
    };
    let psf: PsfChoices = read_group(inputs, "")?;
    let mut choices = Choices::for_psf(psf);
    let mut nested = Vec::new();
    if process.is_restoration() {
        let mut restore: RestoreChoices = read_group(inputs, "")?;
        let options: OptionsInput = read_group(inputs, "")?;
        if let Some(options) = options.options {
            let mut merged = given_fields(&restore);
            for (name, value) in given_fields(&options) {
                if merged.contains_key(&name) {
                    return Err(input_problem(
                        &format!("options.{name}"),
                        format!("give inputs.{name} or inputs.options.{name}, not both"),
                    ));
                }
                merged.insert(name.clone(), value);
                nested.push(name);
            }
            restore = serde_json::from_value(Value::Object(merged))
                .expect("choices read back from their own fields");
        }
        choices.method = process.method();
        choices.restore = restore;
    }
    if process == ProcessId::RestoreTv {
        choices.quality = read_group::<QualityInput>(inputs, "")?.quality;
    }
    let resolved = choices.resolve().map_err(|e| invalid_problem(e, &nested))?;
    let inputs = JobInputs {
        capture,
        psf: resolved.psf,
        restore: process.is_restoration().then_some(resolved.restore),
        depth: resolved.depth,
        quality: choices.quality,
        expected_seconds: None,
    };
    Ok((inputs, source))
}

/// The inputs any process takes, in one object (the `inputs` of the OpenAPI document's execute
/// request); which process takes which is in its description.
pub fn all_inputs_schema() -> RefOr<Schema> {
    inputs_object(
        ProcessId::RestoreTv,
        "Input name -> value; the inputs of each process are in GET /processes/{id}.",
    )
    .into()
}

/// The object of every input `process` takes, and no other.
fn inputs_object(process: ProcessId, description: &str) -> ObjectBuilder {
    let mut object = ObjectBuilder::new()
        .description(Some(description))
        .additional_properties(Some(
            utoipa::openapi::schema::AdditionalProperties::FreeForm(false),
        ));
    for group in process.input_groups() {
        if let RefOr::T(Schema::Object(o)) = group {
            for (name, schema) in o.properties {
                object = object.property(name, schema);
            }
            for name in o.required {
                object = object.required(name);
            }
        }
    }
    object
}

/// The inputs object of an execute request for `process`, as JSON Schema: every input it
/// takes and no other, and no two that exclude each other ([`EXCLUSIVE`], and an input given
/// both by itself and nested in `options`). The schema of its `POST
/// /processes/{id}/execution` body in the API definition.
pub fn inputs_schema(process: ProcessId, description: &str) -> Value {
    let names: Vec<String> = process
        .input_groups()
        .iter()
        .flat_map(property_names)
        .collect();
    let object = Schema::from(inputs_object(process, description));
    let mut schema = serde_json::to_value(object).expect("a schema serialises");
    if let Some(method) = process.method() {
        // The bounds that depend on the method, at the top and nested in `options`.
        let most = if method.is_tv() {
            MAX_TV_ITERATIONS
        } else {
            MAX_RL_ITERATIONS
        };
        for_restore_objects(&mut schema, &mut |o: &mut Value| {
            o["properties"]["iterations"]["maximum"] = json!(most);
            if !method.is_tv() {
                // Only TV takes a prior: tv (the default) is all Lucy-Richardson accepts.
                o["properties"]["prior"] = json!({"enum": ["tv", null]});
                o["properties"]["alpha"] = json!({"enum": [null]});
            }
        });
    }
    // An input counts as given when it is there and not null (null is absent).
    let given =
        |name: &str| json!({"required": [name], "properties": {name: {"not": {"enum": [null]}}}});
    let nested =
        |name: &str| json!({"required": ["options"], "properties": {"options": given(name)}});
    let restore = if process.is_restoration() {
        property_names(&RestoreChoices::schema())
    } else {
        Vec::new()
    };
    let mut both = Vec::new();
    for (a, b) in EXCLUSIVE {
        if !(names.iter().any(|n| n == a) && names.iter().any(|n| n == b)) {
            continue;
        }
        both.push(json!({"allOf": [given(a), given(b)]}));
        if restore.iter().any(|n| n == b) {
            both.push(json!({"allOf": [given(a), nested(b)]}));
        }
        if restore.iter().any(|n| n == a) {
            both.push(json!({"allOf": [nested(a), given(b)]}));
        }
    }
    for n in &restore {
        both.push(json!({"allOf": [given(n), nested(n)]}));
    }
    // alpha is the hyper-laplacian prior's exponent: given (by itself or in `options`) with
    // any other prior, it is refused.
    if process.method().is_some_and(|m| m.is_tv()) {
        let top_hl =
            json!({"required": ["prior"], "properties": {"prior": {"enum": ["hyper-laplacian"]}}});
        let nested_hl = json!({"required": ["options"], "properties": {"options": top_hl.clone()}});
        both.push(json!({"allOf": [
            {"anyOf": [given("alpha"), nested("alpha")]},
            {"not": {"anyOf": [top_hl, nested_hl]}}
        ]}));
    }
    if !both.is_empty() {
        schema["not"] = json!({ "anyOf": both });
    }
    // A stored calibration's id is not empty (the string among the calibration's forms).
    fn ids_not_empty(v: &mut Value) {
        if v.get("type").is_some_and(|t| t == "string") {
            v["minLength"] = json!(1);
        }
        let variants = v.get_mut("oneOf").and_then(Value::as_array_mut);
        for variant in variants.into_iter().flatten() {
            ids_not_empty(variant);
        }
    }
    if schema["properties"]["calibration"].is_object() {
        ids_not_empty(&mut schema["properties"]["calibration"]);
    }
    // The capture is stored (`capture`) or given in the request (`image`, `psd`,
    // `calibration`, optionally `meta`): exactly one of the two forms.
    let absent = json!({"enum": [null]});
    let present = json!({"not": {"enum": [null]}});
    schema["anyOf"] = json!([
        {"required": ["capture"], "properties": {
            "capture": present, "image": absent, "psd": absent, "calibration": absent,
            "meta": absent}},
        {"required": ["image", "psd", "calibration"], "properties": {
            "image": present, "psd": present, "calibration": present, "capture": absent}},
    ]);
    schema
}

/// Calls `f` on the inputs object and on the object form of its nested `options`.
fn for_restore_objects(schema: &mut Value, f: &mut dyn FnMut(&mut Value)) {
    f(schema);
    let variants = schema["properties"]["options"]["oneOf"].as_array_mut();
    for v in variants.into_iter().flatten() {
        if v["properties"].is_object() {
            f(v);
        }
    }
}

/// The summary in `GET /processes`, its links under `base`.
pub fn summary(process: ProcessId, base: &str) -> Value {
    json!({
        "id": process.id(),
        "title": process.title(),
        "version": env!("CARGO_PKG_VERSION"),
        "jobControlOptions": ["async-execute", "dismiss"],
        "outputTransmission": ["reference"],
        "links": [
            {"href": format!("{base}/processes/{}", process.id()), "rel": "self", "type": "application/json", "title": "process description"},
            {"href": format!("{base}/processes/{}/execution", process.id()), "rel": "http://www.opengis.net/def/rel/ogc/1.0/execute", "title": "execute"}
        ]
    })
}

/// An input's schema as a process description gives it: the type alone (its description is
/// the input's title, its optionality `minOccurs`).
fn input_schema(mut schema: Value) -> Value {
    let Some(obj) = schema.as_object_mut() else {
        return schema;
    };
    obj.remove("description");
    // `T | null` of an optional field: the input is optional by `minOccurs` instead.
    if let Some(Value::Array(types)) = obj.get("type") {
        let types: Vec<Value> = types.iter().filter(|t| *t != "null").cloned().collect();
        if types.len() == 1 {
            obj.insert("type".into(), types[0].clone());
        }
    }
    if let Some(Value::Array(alternatives)) = obj.get("oneOf") {
        let rest: Vec<Value> = alternatives
            .iter()
            .filter(|a| a.get("type").is_none_or(|t| t != "null"))
            .cloned()
            .collect();
        if let [only] = rest.as_slice() {
            let only = only.clone();
            obj.remove("oneOf");
            if let Value::Object(inner) = only {
                for (k, v) in inner {
                    obj.entry(k).or_insert(v);
                }
            }
        }
    }
    if let Some(Value::Object(properties)) = obj.get_mut("properties") {
        for (_, p) in properties.iter_mut() {
            *p = input_schema(p.take());
        }
    }
    schema
}

/// The full description in `GET /processes/{id}`.
pub fn description(process: ProcessId, base: &str) -> Value {
    let mut d = summary(process, base);
    let mut inputs = Map::new();
    for group in process.input_groups() {
        let group = serde_json::to_value(group).expect("schemas serialise");
        let required: Vec<&str> = group["required"]
            .as_array()
            .map(|r| r.iter().filter_map(Value::as_str).collect())
            .unwrap_or_default();
        let Some(properties) = group["properties"].as_object() else {
            continue;
        };
        for (name, schema) in properties {
            let title = schema["description"]
                .as_str()
                .unwrap_or_default()
                .to_string();
            let min = usize::from(required.contains(&name.as_str()));
            inputs.insert(
                name.clone(),
                json!({"title": title, "schema": input_schema(schema.clone()), "minOccurs": min, "maxOccurs": 1}),
            );
        }
    }
    let outputs: Map<String, Value> = process
        .outputs()
        .iter()
        .map(|f| {
            (
                f.name.to_string(),
                json!({"title": f.title, "schema": {"type": "string", "contentMediaType": f.media_type}}),
            )
        })
        .collect();
    let obj = d.as_object_mut().expect("summary is an object");
    obj.insert("description".into(), process.description().into());
    obj.insert("inputs".into(), inputs.into());
    obj.insert("outputs".into(), outputs.into());
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(process: ProcessId, inputs: Value) -> Result<JobInputs, Problem> {
        parse_inputs(process, inputs.as_object().unwrap()).map(|(inputs, _)| inputs)
    }

    /// Every restoration flag of `svdeblur restore` is an input of the restorations, under its
    /// name and with its meaning.
    #[test]
    fn every_restore_flag_is_an_input_of_the_same_name() {
        let cli = <crate::cli::Cli as clap::CommandFactory>::command();
        let restore = cli.find_subcommand("restore").unwrap();
        let flags: Vec<String> = restore
            .get_arguments()
            .filter_map(|a| a.get_long().map(str::to_string))
            .collect();
        let tv = description(ProcessId::RestoreTv, "");
        let inputs = tv["inputs"].as_object().unwrap();
        // The files and the method are the capture and the process here; the window tolerance
        // belongs to the capture too (its upload's `meta.window_tolerance_s`).
        for flag in flags {
            if [
                "image",
                "psd",
                "calibration",
                "capture",
                "window-tolerance-s",
                "out",
                "report",
                "psf-grid",
                "method",
                "help",
            ]
            .contains(&flag.as_str())
            {
                continue;
            }
            // A flag's words joined by `-` are the input's joined by `_`.
            assert!(
                inputs.contains_key(&flag.replace('-', "_")),
                "--{flag} is no input of restore-tv"
            );
        }
        let job = parse(
            ProcessId::RestoreTv,
            json!({"capture": "c", "grid": 7, "model": "rigid", "composition": "recursive",
                   "background": "sum", "iterations": 3, "lambda": 0.01, "boundary": "frame", "tile": 4,
                   "precondition": true, "depth": "f32"}),
        )
        .unwrap();
        let restore = job.restore.unwrap();
        assert_eq!(job.psf.grid, 7);
        assert_eq!(job.psf.background, crate::sensor::BackgroundMode::Sum);
        assert_eq!(restore.iterations, Some(3));
        assert_eq!(restore.boundary, crate::operator::Boundary::Frame);
        assert!(restore.precondition);
        assert_eq!(job.depth, Some(SampleDepth::F32));
    }

    #[test]
    fn the_nested_options_of_earlier_clients_are_read_too() {
        let job = parse(
            ProcessId::RestoreLr,
            json!({"capture": "c", "options": {"iterations": 5, "tile": 2}}),
        )
        .unwrap();
        let restore = job.restore.unwrap();
        assert_eq!((restore.method, restore.iterations), (Method::Lr, Some(5)));
        for (inputs, location) in [
            (
                json!({"capture": "c", "iterations": 2, "options": {"iterations": 3}}),
                "options.iterations",
            ),
            (
                json!({"capture": "c", "options": {"iterations": 0}}),
                "options.iterations",
            ),
            (
                json!({"capture": "c", "options": {"sharpness": 3}}),
                "options.sharpness",
            ),
            (
                json!({"capture": "c", "options": {"lambda": "big"}}),
                "options.lambda",
            ),
        ] {
            let p = parse(ProcessId::RestoreTv, inputs.clone()).unwrap_err();
            assert_eq!(
                p.location.as_deref(),
                Some(location),
                "{inputs}: {}",
                p.detail
            );
        }
    }

    /// Each pair the API definition states cannot both be given is refused when both are,
    /// and accepted one at a time.
    #[test]
    fn the_exclusive_inputs_are_refused_together_and_accepted_alone() {
        let sample = |name: &str| match name {
            "grid" => json!(5),
            "psf_tolerance" => json!(0.01),
            "quality" => json!("fast"),
            "iterations" => json!(3),
            other => panic!("no sample value for {other}"),
        };
        for (a, b) in EXCLUSIVE {
            let alone = |n: &str| json!({"capture": "c", n: sample(n)});
            assert!(parse(ProcessId::RestoreTv, alone(a)).is_ok(), "{a} alone");
            assert!(parse(ProcessId::RestoreTv, alone(b)).is_ok(), "{b} alone");
            let both = json!({"capture": "c", a: sample(a), b: sample(b)});
            assert!(parse(ProcessId::RestoreTv, both).is_err(), "{a} with {b}");
            // null is absent.
            let with_null = json!({"capture": "c", a: sample(a), b: null});
            assert!(
                parse(ProcessId::RestoreTv, with_null).is_ok(),
                "{a} with {b}: null"
            );
        }
        // An integral float is an integer, as JSON Schema counts one.
        let floats = json!({"capture": "c", "grid": 5.0, "iterations": 3.0, "lambda": 2.0});
        let parsed = parse(ProcessId::RestoreTv, floats).unwrap();
        assert_eq!(parsed.psf.grid, 5);
        assert!(parse(ProcessId::RestoreTv, json!({"capture": "c", "grid": 5.5})).is_err());
        let nested = json!({"capture": "c", "iterations": 3, "options": {"iterations": 4}});
        assert!(parse(ProcessId::RestoreTv, nested).is_err());
        let schema = inputs_schema(ProcessId::RestoreTv, "");
        let stated = schema["not"]["anyOf"].as_array().unwrap();
        assert!(stated.len() > EXCLUSIVE.len(), "{schema}");
        assert!(
            inputs_schema(ProcessId::Psf, "")["not"]["anyOf"]
                .as_array()
                .unwrap()
                .len()
                == 1
        );
    }

    #[test]
    fn bad_inputs_are_named() {
        for (process, inputs, location) in [
            (ProcessId::Psf, json!({}), "capture"),
            (ProcessId::Psf, json!({"capture": 3}), "capture"),
            (ProcessId::Psf, json!({"capture": "c", "grid": 0}), "grid"),
            (ProcessId::Psf, json!({"capture": "c", "grid": 65}), "grid"),
            (ProcessId::Psf, json!({"capture": "c", "grid": "x"}), "grid"),
            (
                ProcessId::Psf,
                json!({"capture": "c", "model": "rubber"}),
                "model",
            ),
            (
                ProcessId::Psf,
                json!({"capture": "c", "iterations": 3}),
                "iterations",
            ),
            (
                ProcessId::RestoreLr,
                json!({"capture": "c", "quality": "fast"}),
                "quality",
            ),
            (
                ProcessId::RestoreTv,
                json!({"capture": "c", "quality": "fastest"}),
                "quality",
            ),
            (
                ProcessId::RestoreTv,
                json!({"capture": "c", "quality": "fast", "grid": 5}),
                "grid",
            ),
            (
                ProcessId::RestoreTv,
                json!({"capture": "c", "lambda": -1.0}),
                "lambda",
            ),
            (
                ProcessId::RestoreTv,
                json!({"capture": "c", "depth": "u12"}),
                "depth",
            ),
        ] {
            let p = parse(process, inputs.clone()).unwrap_err();
            assert_eq!(p.status, 400);
            assert_eq!(
                p.location.as_deref(),
                Some(location),
                "{inputs}: {}",
                p.detail
            );
        }
        // Enum values are listed from the types.
        let p = parse(ProcessId::Psf, json!({"capture": "c", "model": "rubber"})).unwrap_err();
        assert!(p.detail.contains("`similarity`"), "{}", p.detail);
    }

    #[test]
    fn descriptions_come_from_the_input_types() {
        let psf = description(ProcessId::Psf, "");
        let inputs = psf["inputs"].as_object().unwrap();
        let names: Vec<&str> = inputs.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "background",
                "calibration",
                "capture",
                "composition",
                "grid",
                "image",
                "meta",
                "model",
                "psd",
                "psf_tolerance"
            ]
        );
        // A stored capture, or its files given in the request.
        assert_eq!(inputs["capture"]["minOccurs"], 0);
        assert_eq!(inputs["image"]["schema"]["required"], json!(["href"]));
        assert!(inputs["calibration"]["schema"]["oneOf"].is_array());
        assert_eq!(inputs["grid"]["minOccurs"], 0);
        assert_eq!(inputs["grid"]["schema"]["type"], "integer");
        assert!(inputs["grid"]["schema"].get("default").is_none());
        assert_eq!(
            inputs["psf_tolerance"]["schema"]["default"],
            crate::pipeline::DEFAULT_PSF_TOLERANCE
        );
        let models: Vec<Value> = <crate::motion::MotionModel as clap::ValueEnum>::value_variants()
            .iter()
            .map(|m| serde_json::to_value(m).unwrap())
            .collect();
        assert_eq!(inputs["model"]["schema"]["enum"], Value::from(models));
        assert!(inputs["model"]["title"]
            .as_str()
            .unwrap()
            .contains("motion model"));
        let tv = description(ProcessId::RestoreTv, "");
        assert_eq!(tv["inputs"]["quality"]["schema"]["type"], "string");
        assert!(tv["inputs"]["options"]["schema"]["properties"]["iterations"].is_object());
        assert!(description(ProcessId::RestoreLr, "")["inputs"]
            .get("quality")
            .is_none());
    }

    #[test]
    fn a_capture_is_stored_or_given_not_both() {
        let given = json!({
            "image": {"href": "https://example.org/frame.tif", "type": "image/tiff"},
            "psd": {"href": "https://example.org/psd.csv"},
            "calibration": {"value": {"image": {"width": 4, "height": 4}}, "mediaType": "application/json"},
            "meta": {"value": {"exposure_start_s": 0.1}},
        });
        let (inputs, source) = parse_inputs(ProcessId::Psf, given.as_object().unwrap()).unwrap();
        assert_eq!(inputs.capture, "");
        let CaptureSource::Given(g) = source else {
            panic!("a given capture")
        };
        assert_eq!(g.image.media_type.as_deref(), Some("image/tiff"));
        assert!(matches!(
            g.calibration,
            CalibrationInput::Json(JsonInput::Inline(_))
        ));
        assert!(matches!(g.meta, Some(JsonInput::Inline(_))));
        let (_, source) = parse_inputs(
            ProcessId::Psf,
            json!({"image": {"href": "h"}, "psd": {"href": "p"}, "calibration": "cal-1"})
                .as_object()
                .unwrap(),
        )
        .unwrap();
        let CaptureSource::Given(g) = source else {
            panic!("a given capture")
        };
        assert_eq!(g.calibration, CalibrationInput::Stored("cal-1".into()));
        for (inputs, location) in [
            (json!({"capture": "c", "image": {"href": "h"}}), "image"),
            (
                json!({"image": {"href": "h"}, "psd": {"href": "p"}}),
                "calibration",
            ),
            (json!({"psd": {"href": "p"}, "calibration": "c"}), "image"),
            (json!({"meta": {"value": {}}}), "image"),
            (
                json!({"image": "h", "psd": {"href": "p"}, "calibration": "c"}),
                "image",
            ),
            (
                json!({"image": {"href": "h", "x": 1}, "psd": {"href": "p"}, "calibration": "c"}),
                "image.x",
            ),
            (
                json!({"image": {"href": "h"}, "psd": {"href": "p"}, "calibration": 3}),
                "calibration",
            ),
            (
                json!({"image": {"href": "h"}, "psd": {"href": "p"}, "calibration": {"value": {}, "mediaType": "text/csv"}}),
                "calibration",
            ),
            (
                json!({"image": {"href": "h"}, "psd": {"href": "p"}, "calibration": "c", "meta": [1]}),
                "meta",
            ),
        ] {
            let p = parse(ProcessId::Psf, inputs.clone()).unwrap_err();
            assert_eq!(p.status, 400);
            assert_eq!(
                p.location.as_deref(),
                Some(location),
                "{inputs}: {}",
                p.detail
            );
        }
    }
}
