//! The API definition in OpenAPI 3.0.3, for the OGC conformance class `oas30` (utoipa 5 writes
//! OpenAPI 3.1). [`convert`] is a faithful down-conversion of the generated 3.1 document: every
//! 3.1-only construct is either rewritten into its 3.0 form or, where 3.0 has none, reported as
//! [`Untranslatable`] (so a change of the API that needs one fails the tests instead of
//! shipping a wrong document).
//!
//! Rewrites, in schemas: `type: [T, "null"]` -> `type: T, nullable: true`; a `"null"`
//! alternative of `oneOf`/`anyOf` -> `nullable: true` (a single remaining `$ref` becomes
//! `allOf: [$ref]`, the usual 3.0 spelling of a nullable reference); `examples: [a, ...]` ->
//! `example: a`; `const: v` -> `enum: [v]`; numeric `exclusiveMinimum`/`exclusiveMaximum` ->
//! `minimum`/`maximum` with the boolean flag; `contentMediaType` (with `contentEncoding:
//! base64`) -> `format: binary` (`byte`); `$comment` dropped; `$ref` with siblings -> `allOf:
//! [$ref]` beside them (3.0 ignores a reference's siblings); boolean schemas -> `{}` / `{not:
//! {}}`. Elsewhere: `openapi: 3.0.3`, `jsonSchemaDialect` dropped, `info.license.identifier`
//! dropped (3.0 has name and url only), siblings of a non-schema `$ref` dropped.

use serde_json::{json, Map, Value};

/// A construct of the 3.1 document that OpenAPI 3.0 cannot express.
#[derive(Debug, thiserror::Error)]
#[error("{at}: {what} has no OpenAPI 3.0 form")]
pub struct Untranslatable {
    /// JSON pointer-like path of the construct.
    pub at: String,
    pub what: String,
}

fn untranslatable(at: &str, what: impl Into<String>) -> Untranslatable {
    Untranslatable {
        at: at.to_string(),
        what: what.into(),
    }
}

/// JSON Schema 2020-12 keywords with no OpenAPI 3.0 equivalent.
const NO_30_FORM: &[&str] = &[
    "prefixItems",
    "$defs",
    "if",
    "then",
    "else",
    "dependentSchemas",
    "dependentRequired",
    "unevaluatedProperties",
    "unevaluatedItems",
    "patternProperties",
    "propertyNames",
    "contains",
    "minContains",
    "maxContains",
    "$id",
    "$anchor",
    "$dynamicRef",
    "$dynamicAnchor",
    "$schema",
    "contentSchema",
];

/// The HTTP methods of a path item.
const METHODS: [&str; 8] = [
    "get", "put", "post", "delete", "options", "head", "patch", "trace",
];

/// Converts an OpenAPI 3.1 document to OpenAPI 3.0.3.
pub fn convert(doc: &Value) -> Result<Value, Untranslatable> {
    let mut out = doc.clone();
    let Some(root) = out.as_object_mut() else {
        return Err(untranslatable("", "a document that is not an object"));
    };
    root.insert("openapi".into(), json!("3.0.3"));
    root.remove("jsonSchemaDialect");
    if root.get("webhooks").is_some_and(|w| w != &json!({})) {
        return Err(untranslatable("/webhooks", "webhooks"));
    }
    root.remove("webhooks");
    if let Some(info) = root.get_mut("info").and_then(Value::as_object_mut) {
        if info.contains_key("summary") {
            return Err(untranslatable("/info/summary", "info.summary"));
        }
        if let Some(license) = info.get_mut("license").and_then(Value::as_object_mut) {
            license.remove("identifier");
        }
    }
    if let Some(paths) = root.get_mut("paths").and_then(Value::as_object_mut) {
        for (p, item) in paths.iter_mut() {
            path_item(item, &format!("/paths/{}", escape(p)))?;
        }
    }
    if let Some(components) = root.get_mut("components").and_then(Value::as_object_mut) {
        if components.contains_key("pathItems") {
            return Err(untranslatable(
                "/components/pathItems",
                "components.pathItems",
            ));
        }
        let each = |components: &mut Map<String, Value>,
                    kind: &str,
                    f: fn(&mut Value, &str) -> Result<(), Untranslatable>| {
            if let Some(map) = components.get_mut(kind).and_then(Value::as_object_mut) {
                for (name, v) in map.iter_mut() {
                    f(v, &format!("/components/{kind}/{}", escape(name)))?;
                }
            }
            Ok(())
        };
        each(components, "schemas", schema)?;
        each(components, "parameters", parameter)?;
        each(components, "headers", parameter)?;
        each(components, "requestBodies", with_content)?;
        each(components, "responses", response)?;
    }
    Ok(out)
}

/// JSON pointer escaping of one path segment.
fn escape(segment: &str) -> String {
    segment.replace('~', "~0").replace('/', "~1")
}

/// A non-schema object that may be a Reference Object: in 3.0 a reference has no siblings.
/// Returns whether it was one.
fn reference(v: &mut Value) -> bool {
    match v.as_object_mut() {
        Some(obj) if obj.contains_key("$ref") => {
            obj.retain(|k, _| k == "$ref");
            true
        }
        _ => false,
    }
}

fn path_item(item: &mut Value, at: &str) -> Result<(), Untranslatable> {
    if reference(item) {
        return Ok(());
    }
    let Some(obj) = item.as_object_mut() else {
        return Ok(());
    };
    parameters(obj, at)?;
    for method in METHODS {
        let Some(op) = obj.get_mut(method).and_then(Value::as_object_mut) else {
            continue;
        };
        let at = format!("{at}/{method}");
        parameters(op, &at)?;
        if let Some(body) = op.get_mut("requestBody") {
            with_content(body, &format!("{at}/requestBody"))?;
        }
        if let Some(responses) = op.get_mut("responses").and_then(Value::as_object_mut) {
            for (code, r) in responses.iter_mut() {
                response(r, &format!("{at}/responses/{code}"))?;
            }
        }
        if let Some(callbacks) = op.get_mut("callbacks").and_then(Value::as_object_mut) {
            for (name, cb) in callbacks.iter_mut() {
                let Some(cb) = cb.as_object_mut() else {
                    continue;
                };
                for (expr, item) in cb.iter_mut() {
                    path_item(
                        item,
                        &format!("{at}/callbacks/{}/{}", escape(name), escape(expr)),
                    )?;
                }
            }
        }
    }
    Ok(())
}

fn parameters(obj: &mut Map<String, Value>, at: &str) -> Result<(), Untranslatable> {
    if let Some(list) = obj.get_mut("parameters").and_then(Value::as_array_mut) {
        for (i, p) in list.iter_mut().enumerate() {
            parameter(p, &format!("{at}/parameters/{i}"))?;
        }
    }
    Ok(())
}

/// A parameter or header: a schema, or content.
fn parameter(p: &mut Value, at: &str) -> Result<(), Untranslatable> {
    if reference(p) {
        return Ok(());
    }
    if let Some(s) = p.get_mut("schema") {
        schema(s, &format!("{at}/schema"))?;
    }
    with_content(p, at)
}

fn response(r: &mut Value, at: &str) -> Result<(), Untranslatable> {
    if reference(r) {
        return Ok(());
    }
    if let Some(headers) = r.get_mut("headers").and_then(Value::as_object_mut) {
        for (name, h) in headers.iter_mut() {
            parameter(h, &format!("{at}/headers/{}", escape(name)))?;
        }
    }
    with_content(r, at)
}

/// The schemas of an object's `content` media types (request bodies, responses, parameters).
fn with_content(v: &mut Value, at: &str) -> Result<(), Untranslatable> {
    if reference(v) {
        return Ok(());
    }
    if let Some(content) = v.get_mut("content").and_then(Value::as_object_mut) {
        for (media, m) in content.iter_mut() {
            if let Some(s) = m.get_mut("schema") {
                schema(s, &format!("{at}/content/{}/schema", escape(media)))?;
            }
        }
    }
    Ok(())
}

/// Whether `v` is the schema of null alone.
fn is_null_schema(v: &Value) -> bool {
    v == &json!({"type": "null"})
}

/// Converts one schema and, first, the schemas inside it.
fn schema(v: &mut Value, at: &str) -> Result<(), Untranslatable> {
    if let Value::Bool(b) = v {
        *v = if *b { json!({}) } else { json!({"not": {}}) };
        return Ok(());
    }
    let Some(obj) = v.as_object_mut() else {
        return Err(untranslatable(at, "a schema that is not an object"));
    };
    if let Some(k) = NO_30_FORM.iter().find(|k| obj.contains_key(**k)) {
        return Err(untranslatable(at, format!("the keyword {k}")));
    }
    if let Some(props) = obj.get_mut("properties").and_then(Value::as_object_mut) {
        for (name, p) in props.iter_mut() {
            schema(p, &format!("{at}/properties/{}", escape(name)))?;
        }
    }
    for key in ["items", "not"] {
        if let Some(s) = obj.get_mut(key) {
            schema(s, &format!("{at}/{key}"))?;
        }
    }
    if let Some(s) = obj.get_mut("additionalProperties") {
        if s.is_object() {
            schema(s, &format!("{at}/additionalProperties"))?;
        }
    }
    for key in ["allOf", "anyOf", "oneOf"] {
        if let Some(list) = obj.get_mut(key).and_then(Value::as_array_mut) {
            for (i, s) in list.iter_mut().enumerate() {
                if !is_null_schema(s) {
                    schema(s, &format!("{at}/{key}/{i}"))?;
                }
            }
        }
    }
    keywords(obj, at)?;
    nullable_alternatives(obj, at)?;
    if obj.contains_key("$ref") && obj.len() > 1 {
        let target = obj.remove("$ref").expect("checked");
        let mut all = match obj.remove("allOf") {
            Some(Value::Array(a)) => a,
            _ => Vec::new(),
        };
        all.insert(0, json!({"$ref": target}));
        obj.insert("allOf".into(), Value::Array(all));
    }
    Ok(())
}

/// The keyword-level rewrites of one schema object.
fn keywords(obj: &mut Map<String, Value>, at: &str) -> Result<(), Untranslatable> {
    obj.remove("$comment");
    if let Some(c) = obj.remove("const") {
        obj.insert("enum".into(), json!([c]));
    }
    if let Some(examples) = obj.remove("examples") {
        match examples {
            Value::Array(mut a) if !a.is_empty() => {
                obj.insert("example".into(), a.swap_remove(0));
            }
            Value::Array(_) => {}
            other => {
                return Err(untranslatable(
                    at,
                    format!("examples that are not a list: {other}"),
                ))
            }
        }
    }
    for (exclusive, bound) in [
        ("exclusiveMinimum", "minimum"),
        ("exclusiveMaximum", "maximum"),
    ] {
        if let Some(n) = obj.get(exclusive).filter(|n| n.is_number()).cloned() {
            obj.insert(bound.into(), n);
            obj.insert(exclusive.into(), json!(true));
        }
    }
    if let Some(media) = obj.remove("contentMediaType") {
        let format = match obj
            .remove("contentEncoding")
            .as_ref()
            .and_then(Value::as_str)
        {
            Some("base64") => "byte",
            None => "binary",
            Some(other) => {
                return Err(untranslatable(
                    at,
                    format!("contentEncoding {other} of {media}"),
                ))
            }
        };
        obj.entry("format").or_insert_with(|| json!(format));
    } else if let Some(e) = obj.remove("contentEncoding") {
        if e != "base64" {
            return Err(untranslatable(at, format!("contentEncoding {e}")));
        }
        obj.entry("format").or_insert_with(|| json!("byte"));
    }
    match obj.get("type").cloned() {
        Some(Value::Array(types)) => {
            let non_null: Vec<Value> = types.iter().filter(|t| *t != "null").cloned().collect();
            if non_null.len() != 1 {
                return Err(untranslatable(
                    at,
                    format!("the type list {}", Value::Array(types)),
                ));
            }
            if non_null.len() < types.len() {
                obj.insert("nullable".into(), json!(true));
            }
            obj.insert("type".into(), non_null[0].clone());
        }
        Some(t) if t == "null" => return Err(untranslatable(at, "type null alone")),
        _ => {}
    }
    Ok(())
}

/// `oneOf`/`anyOf` with a `{"type": "null"}` alternative: the schema is nullable.
fn nullable_alternatives(obj: &mut Map<String, Value>, at: &str) -> Result<(), Untranslatable> {
    for key in ["oneOf", "anyOf"] {
        let Some(Value::Array(list)) = obj.get(key) else {
            continue;
        };
        if !list.iter().any(is_null_schema) {
            continue;
        }
        let rest: Vec<Value> = list
            .iter()
            .filter(|s| !is_null_schema(s))
            .cloned()
            .collect();
        obj.remove(key);
        obj.insert("nullable".into(), json!(true));
        match rest.as_slice() {
            [] => return Err(untranslatable(at, format!("{key} of null alone"))),
            [only] if only.get("$ref").is_some() => {
                let mut all = match obj.remove("allOf") {
                    Some(Value::Array(a)) => a,
                    _ => Vec::new(),
                };
                all.push(only.clone());
                obj.insert("allOf".into(), Value::Array(all));
            }
            [Value::Object(only)] if only.keys().all(|k| !obj.contains_key(k)) => {
                obj.extend(only.clone());
            }
            _ => {
                obj.insert(key.into(), Value::Array(rest));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn doc(schema: Value) -> Value {
        json!({
            "openapi": "3.1.0",
            "jsonSchemaDialect": "https://spec.openapis.org/oas/3.1/dialect/base",
            "info": {"title": "t", "version": "1", "license": {"name": "MIT", "identifier": "MIT"}},
            "paths": {"/a": {"get": {
                "parameters": [{"name": "q", "in": "query", "schema": {"type": ["integer", "null"], "examples": [3]}}],
                "responses": {"200": {"description": "ok", "content": {"application/json": {
                    "schema": {"$ref": "#/components/schemas/S"},
                    "examples": {"one": {"value": {"examples": [1]}}}
                }}}}
            }}},
            "components": {"schemas": {"S": schema}}
        })
    }

    #[test]
    fn every_rewrite_gives_its_30_form() {
        let s = json!({
            "type": "object",
            "$comment": "gone",
            "properties": {
                "examples": {"type": "string", "const": "x"},
                "n": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 1},
                "blob": {"type": "string", "contentMediaType": "application/octet-stream"},
                "b64": {"type": "string", "contentMediaType": "image/png", "contentEncoding": "base64"},
                "sub": {"oneOf": [{"type": "null"}, {"$ref": "#/components/schemas/T"}], "description": "d"},
                "inline": {"anyOf": [{"type": "string", "format": "uri"}, {"type": "null"}]},
                "either": {"oneOf": [{"type": "null"}, {"type": "string"}, {"type": "integer"}]},
                "described": {"$ref": "#/components/schemas/T", "description": "d"},
                "any": true,
                "none": false,
                "list": {"type": "array", "items": {"type": ["string", "null"]}}
            }
        });
        let out = convert(&doc(s)).unwrap();
        assert_eq!(out["openapi"], "3.0.3");
        assert!(out.get("jsonSchemaDialect").is_none());
        assert_eq!(out["info"]["license"], json!({"name": "MIT"}));
        let q = &out["paths"]["/a"]["get"]["parameters"][0]["schema"];
        assert_eq!(
            q,
            &json!({"type": "integer", "nullable": true, "example": 3})
        );
        // Media-type examples (an OpenAPI map, not a schema keyword) are left alone.
        let media = &out["paths"]["/a"]["get"]["responses"]["200"]["content"]["application/json"];
        assert_eq!(media["examples"]["one"]["value"], json!({"examples": [1]}));
        let p = &out["components"]["schemas"]["S"]["properties"];
        assert!(out["components"]["schemas"]["S"].get("$comment").is_none());
        assert_eq!(p["examples"], json!({"type": "string", "enum": ["x"]}));
        assert_eq!(
            p["n"],
            json!({"type": "number", "minimum": 0, "exclusiveMinimum": true, "maximum": 1, "exclusiveMaximum": true})
        );
        assert_eq!(p["blob"], json!({"type": "string", "format": "binary"}));
        assert_eq!(p["b64"], json!({"type": "string", "format": "byte"}));
        assert_eq!(
            p["sub"],
            json!({"allOf": [{"$ref": "#/components/schemas/T"}], "nullable": true, "description": "d"})
        );
        assert_eq!(
            p["inline"],
            json!({"type": "string", "format": "uri", "nullable": true})
        );
        assert_eq!(
            p["either"],
            json!({"oneOf": [{"type": "string"}, {"type": "integer"}], "nullable": true})
        );
        assert_eq!(
            p["described"],
            json!({"allOf": [{"$ref": "#/components/schemas/T"}], "description": "d"})
        );
        assert_eq!(p["any"], json!({}));
        assert_eq!(p["none"], json!({"not": {}}));
        assert_eq!(
            p["list"]["items"],
            json!({"type": "string", "nullable": true})
        );
    }

    #[test]
    fn constructs_without_a_30_form_are_reported_where_they_are() {
        for (s, at) in [
            (
                json!({"type": "array", "prefixItems": [{"type": "string"}]}),
                "/components/schemas/S",
            ),
            (
                json!({"properties": {"x": {"type": ["string", "integer"]}}}),
                "/components/schemas/S/properties/x",
            ),
            (json!({"type": "null"}), "/components/schemas/S"),
            (json!({"if": {"type": "string"}}), "/components/schemas/S"),
            (
                json!({"type": "string", "contentEncoding": "base32"}),
                "/components/schemas/S",
            ),
        ] {
            let e = convert(&doc(s.clone())).unwrap_err();
            assert_eq!(e.at, at, "{s}: {e}");
        }
        let mut d = doc(json!({}));
        d["webhooks"] = json!({"w": {}});
        assert_eq!(convert(&d).unwrap_err().at, "/webhooks");
    }
}
