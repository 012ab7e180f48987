//! Uploads over real HTTP: an idempotent retry returns the first result, and every kind of bad
//! input gets its 4xx problem naming the part, line, field or sample — while the server keeps
//! serving and what it accepted before stays intact.

use crate::support::{assert_problem, small, spawn_app, TestApp};
use reqwest::StatusCode;
use serde_json::{json, Value};

/// Uploads `parts` and checks the problem: status, `source`, and words of the detail.
async fn rejected(
    app: &TestApp,
    parts: Vec<(&str, &str, Vec<u8>)>,
    status: StatusCode,
    source: &str,
    words: &[&str],
) -> Value {
    let body = assert_problem(app.upload(parts, None).await, status).await;
    assert_eq!(body["source"], source, "{body}");
    let detail = body["detail"].as_str().unwrap();
    for w in words {
        assert!(detail.contains(w), "'{w}' not in: {body}");
    }
    body
}

fn replace(parts: &mut [(&'static str, &'static str, Vec<u8>)], name: &str, bytes: Vec<u8>) {
    parts.iter_mut().find(|p| p.0 == name).unwrap().2 = bytes;
}

#[tokio::test]
async fn a_retried_upload_returns_the_first_result() {
    let app = spawn_app(&[]);
    let f = small();
    let cal_id = app.calibration_id(&f.calibration).await;
    let meta = json!({"calibration_id": cal_id});
    let first = app.upload(f.parts(meta.clone()), Some("frame-0042")).await;
    assert_eq!(first.status(), StatusCode::CREATED);
    let first: Value = first.json().await.unwrap();
    let again = app.upload(f.parts(meta.clone()), Some("frame-0042")).await;
    assert_eq!(again.status(), StatusCode::CREATED);
    assert_eq!(again.headers()["idempotent-replayed"], "true");
    assert_eq!(
        again.headers()["location"],
        app.url(&format!("/captures/{}", first["id"].as_str().unwrap()))
            .as_str()
    );
    let again: Value = again.json().await.unwrap();
    assert_eq!(again, first);
    // The same key with other content is refused, and nothing new is stored.
    let changed = app
        .upload(
            f.parts(json!({"calibration_id": cal_id, "tags": {"frame": 2}})),
            Some("frame-0042"),
        )
        .await;
    let b = assert_problem(changed, StatusCode::UNPROCESSABLE_ENTITY).await;
    assert_eq!(b["source"], "Idempotency-Key");
    // Without the key (or with another) it is a new capture.
    let other: Value = app
        .upload(f.parts(meta), Some("frame-0043"))
        .await
        .json()
        .await
        .unwrap();
    assert_ne!(other["id"], first["id"]);
    // Same content is stored once.
    assert_eq!(other["image"]["sha256"], first["image"]["sha256"]);
    assert_problem(
        app.upload(f.parts(json!({})), Some(&"k".repeat(300))).await,
        StatusCode::BAD_REQUEST,
    )
    .await;

    // A retried execution too; a key reused with another body is refused.
    let capture = first["id"].as_str().unwrap();
    let body = json!({"inputs": {"capture": capture, "grid": 3}});
    let exec = |body: Value| {
        let app = &app;
        async move {
            app.client
                .post(app.url("/processes/psf/execution"))
                .header("Idempotency-Key", "run-1")
                .json(&body)
                .send()
                .await
                .unwrap()
        }
    };
    let a: Value = exec(body.clone()).await.json().await.unwrap();
    let b = exec(body).await;
    assert_eq!(b.headers()["idempotent-replayed"], "true");
    assert_eq!(b.json::<Value>().await.unwrap()["jobID"], a["jobID"]);
    let c = exec(json!({"inputs": {"capture": capture, "grid": 4}})).await;
    assert_problem(c, StatusCode::UNPROCESSABLE_ENTITY).await;
    assert_eq!(
        app.get_json("/jobs").await["jobs"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
}

#[tokio::test]
async fn a_retried_calibration_returns_the_first_result() {
    let app = spawn_app(&[]);
    let f = small();
    let first = app
        .post_calibration_with_key(&f.calibration, Some("cal-1"))
        .await;
    assert_eq!(first.status(), StatusCode::CREATED);
    let location = first.headers()["location"].clone();
    let first: Value = first.json().await.unwrap();
    let again = app
        .post_calibration_with_key(&f.calibration, Some("cal-1"))
        .await;
    assert_eq!(again.status(), StatusCode::CREATED);
    assert_eq!(again.headers()["idempotent-replayed"], "true");
    assert_eq!(again.headers()["location"], location);
    assert_eq!(again.json::<Value>().await.unwrap(), first);
    assert_eq!(
        crate::support::row_count(&app.data_dir, "calibrations").await,
        1
    );
    // The same key with another body is refused, naming the header; nothing is stored.
    let other = f.calibration.replacen('{', "{ ", 1);
    let b = assert_problem(
        app.post_calibration_with_key(&other, Some("cal-1")).await,
        StatusCode::UNPROCESSABLE_ENTITY,
    )
    .await;
    assert_eq!(b["source"], "Idempotency-Key", "{b}");
    let b = assert_problem(
        app.post_calibration_with_key(&f.calibration, Some(""))
            .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["source"], "Idempotency-Key", "{b}");
    assert_eq!(
        crate::support::row_count(&app.data_dir, "calibrations").await,
        1
    );
    // Another key, or none, stores a new one.
    let new: Value = app
        .post_calibration_with_key(&f.calibration, Some("cal-2"))
        .await
        .json()
        .await
        .unwrap();
    assert_ne!(new["id"], first["id"]);
    app.calibration_id(&f.calibration).await;
    assert_eq!(
        crate::support::row_count(&app.data_dir, "calibrations").await,
        3
    );
}

#[tokio::test]
async fn every_bad_input_gets_its_problem_and_the_server_keeps_serving() {
    let app = spawn_app(&[
        "--max-pixels",
        "10000",
        "--max-image-bytes",
        "300000",
        "--max-body-bytes",
        "2000000",
        "--max-json-bytes",
        "20000",
    ]);
    let f = small();
    let cal_id = app.calibration_id(&f.calibration).await;
    let good = app.capture_id(&f, json!({"calibration_id": cal_id})).await;
    let meta = json!({"calibration_id": cal_id});
    let parts = || f.parts(meta.clone());

    // Calibrations.
    let b = assert_problem(
        app.post_calibration("{\"image\": {\"width\": 10,").await,
        StatusCode::UNPROCESSABLE_ENTITY,
    )
    .await;
    assert_eq!(b["location"], "line 1, column 23", "{b}");
    let b = assert_problem(
        app.post_calibration(r#"{"image": {"width": 10, "height": 10}, "psds": []}"#)
            .await,
        StatusCode::UNPROCESSABLE_ENTITY,
    )
    .await;
    assert_eq!(b["location"], "psds", "{b}");
    let b = assert_problem(
        app.post_calibration(r#"{"image": {"width": 10, "height": 10}, "psds": [{"id": "a", "scale_px_per_v": -1, "theta_rad": 0, "center_px": [1, 1]}]}"#).await,
        StatusCode::UNPROCESSABLE_ENTITY,
    ).await;
    assert!(
        b["detail"].as_str().unwrap().contains("scale_px_per_v"),
        "{b}"
    );
    assert_problem(
        app.post_calibration(&format!("{{\"pad\": \"{}\"}}", "x".repeat(30000)))
            .await,
        StatusCode::PAYLOAD_TOO_LARGE,
    )
    .await;
    assert_problem(app.get("/calibrations/none").await, StatusCode::NOT_FOUND).await;

    // Images: corrupt, unsupported, over the pixel limit (from the header), over the byte limit.
    let mut p = parts();
    let mut corrupt = f.image_png[..40].to_vec();
    corrupt.extend_from_slice(&[0u8; 64]);
    replace(&mut p, "image", corrupt);
    rejected(
        &app,
        p,
        StatusCode::UNPROCESSABLE_ENTITY,
        "blurred.png",
        &["PNG"],
    )
    .await;
    let mut p = parts();
    replace(&mut p, "image", b"GIF89a\x01\x00\x01\x00".to_vec());
    rejected(
        &app,
        p,
        StatusCode::UNPROCESSABLE_ENTITY,
        "blurred.png",
        &["not a PNG or TIFF"],
    )
    .await;
    // A frame over the pixel limit: its calibration is refused when stored, and its image,
    // uploaded with another calibration, from its header.
    let big = crate::support::fixture(200, 100, 50, 1.0);
    let r = app.post_calibration(&big.calibration).await;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let body: Value = r.json().await.unwrap();
    let text = body.to_string();
    assert!(
        text.contains("200 x 100") && text.contains("exceeds the image limit"),
        "{text}"
    );
    assert_eq!(body["location"], "image", "{body}");
    let mut p = parts();
    replace(&mut p, "image", big.image_png.clone());
    rejected(
        &app,
        p,
        StatusCode::UNPROCESSABLE_ENTITY,
        "blurred.png",
        &["200 x 100", "exceeds the limit"],
    )
    .await;
    let mut p = parts();
    replace(&mut p, "image", vec![0u8; 400_000]);
    rejected(&app, p, StatusCode::PAYLOAD_TOO_LARGE, "image", &["300000"]).await;
    let wrong_size = crate::support::fixture(64, 64, 50, 1.0);
    let mut p = parts();
    replace(&mut p, "image", wrong_size.image_png.clone());
    let b = rejected(
        &app,
        p,
        StatusCode::UNPROCESSABLE_ENTITY,
        "image",
        &["64 x 64", "96 x 64"],
    )
    .await;
    assert_eq!(b["location"], "size");

    // Body over the limit: refused from its Content-Length before the body is read, so a
    // client still writing the body may see the connection closed instead of the 413 (the
    // answer before `100 Continue` is checked over raw TCP in `refusals`); either way nothing
    // is stored and the server keeps serving (below).
    let mut p = parts();
    replace(&mut p, "psd", vec![b'1'; 2_100_000]);
    match app.try_upload(p, None).await {
        Ok(r) => {
            assert_problem(r, StatusCode::PAYLOAD_TOO_LARGE).await;
        }
        Err(e) => assert!(e.is_request(), "{e:?}"),
    }

    // PSD streams: malformed row, non-finite value, unknown PSD ids (with line numbers).
    let csv = String::from_utf8(f.psd_csv.clone()).unwrap();
    let mut lines: Vec<String> = csv.lines().map(str::to_string).collect();
    let mut bad = lines.clone();
    bad[5] = "0.1,1,2".into();
    let mut p = parts();
    replace(&mut p, "psd", (bad.join("\n") + "\n").into_bytes());
    let b = rejected(
        &app,
        p,
        StatusCode::UNPROCESSABLE_ENTITY,
        "psd",
        &["line 6"],
    )
    .await;
    assert_eq!(b["location"], "line 6");
    let mut bad = lines.clone();
    let mut cells: Vec<&str> = bad[9].split(',').collect();
    cells[2] = "NaN";
    bad[9] = cells.join(",");
    let mut p = parts();
    replace(&mut p, "psd", (bad.join("\n") + "\n").into_bytes());
    let b = rejected(
        &app,
        p,
        StatusCode::UNPROCESSABLE_ENTITY,
        "psd",
        &["non-finite"],
    )
    .await;
    assert_eq!(b["location"], "line 10, column 'p0.y'", "{b}");
    lines[0] = lines[0].replace("p2.", "q9.");
    let mut p = parts();
    replace(&mut p, "psd", (lines.join("\n") + "\n").into_bytes());
    rejected(
        &app,
        p,
        StatusCode::UNPROCESSABLE_ENTITY,
        "psd",
        &["q9", "not in the calibration"],
    )
    .await;

    // Metadata: exposure window outside the stream, unknown calibration, bad JSON, a known field
    // of the wrong type (fields of the station's own are kept: tests/api/captures.rs).
    let b = rejected(
        &app,
        f.parts(json!({"calibration_id": cal_id, "exposure_end_s": 5.0})),
        StatusCode::UNPROCESSABLE_ENTITY,
        "meta",
        &["outside the stream"],
    )
    .await;
    assert_eq!(b["location"], "exposure_end_s");
    let b = rejected(
        &app,
        f.parts(json!({"calibration_id": "nope"})),
        StatusCode::UNPROCESSABLE_ENTITY,
        "meta",
        &["no calibration 'nope'"],
    )
    .await;
    assert_eq!(b["location"], "calibration_id");
    let mut p = parts();
    replace(&mut p, "meta", b"{\"calibration_id\": ".to_vec());
    rejected(&app, p, StatusCode::UNPROCESSABLE_ENTITY, "meta", &["JSON"]).await;
    rejected(
        &app,
        f.parts(json!({"calibration_id": cal_id, "exposure_start_s": "soon"})),
        StatusCode::UNPROCESSABLE_ENTITY,
        "meta",
        &["invalid type"],
    )
    .await;

    // Parts: missing, unknown, twice.
    let mut p = parts();
    p.retain(|x| x.0 != "psd");
    rejected(&app, p, StatusCode::BAD_REQUEST, "psd", &["missing"]).await;
    let mut p = parts();
    p.push(("extra", "x", vec![1]));
    rejected(&app, p, StatusCode::BAD_REQUEST, "extra", &["unknown part"]).await;
    let mut p = parts();
    p.push(("meta", "m", b"{}".to_vec()));
    rejected(&app, p, StatusCode::BAD_REQUEST, "meta", &["twice"]).await;
    let r = app
        .client
        .post(app.url("/captures"))
        .body("plain")
        .send()
        .await
        .unwrap();
    assert_problem(r, StatusCode::BAD_REQUEST).await;

    // Execution inputs.
    let b = assert_problem(
        app.execute("psf", json!({"inputs": {"capture": good, "gird": 5}}))
            .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "gird");
    let b = assert_problem(
        app.execute("psf", json!({"inputs": {"capture": good, "grid": 0}}))
            .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "grid");
    let b = assert_problem(
        app.execute(
            "psf",
            json!({"inputs": {"capture": good, "model": "projective"}}),
        )
        .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "model");
    assert_problem(
        app.execute("psf", json!({"inputs": {}})).await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    let b = assert_problem(
        app.execute("psf", json!({"inputs": {"capture": "nope"}}))
            .await,
        StatusCode::UNPROCESSABLE_ENTITY,
    )
    .await;
    assert_eq!(b["location"], "capture");
    assert_problem(
        app.execute("psf", json!({"input": {}})).await,
        StatusCode::UNPROCESSABLE_ENTITY,
    )
    .await;
    let r = app
        .client
        .post(app.url("/processes/psf/execution"))
        .header("content-type", "application/json")
        .body("{")
        .send()
        .await
        .unwrap();
    assert_problem(r, StatusCode::BAD_REQUEST).await;
    assert_problem(
        app.execute("blur", json!({"inputs": {}})).await,
        StatusCode::NOT_FOUND,
    )
    .await;

    // Unknown ids and routes.
    assert_problem(app.get("/captures/nope").await, StatusCode::NOT_FOUND).await;
    assert_problem(app.get("/jobs/nope").await, StatusCode::NOT_FOUND).await;
    assert_problem(app.get("/jobs/nope/results").await, StatusCode::NOT_FOUND).await;
    assert_problem(app.get("/nowhere").await, StatusCode::NOT_FOUND).await;

    // Still serving, and the capture accepted first is intact and usable.
    assert_eq!(app.get("/healthz").await.status(), StatusCode::OK);
    assert_eq!(app.get("/readyz").await.status(), StatusCode::OK);
    let capture = app.get_json(&format!("/captures/{good}")).await;
    assert_eq!(capture["psd"]["samples"], 200);
    let job = app.job_id("psf", json!({"capture": good, "grid": 3})).await;
    let done = app
        .wait_final(&job, std::time::Duration::from_secs(60))
        .await;
    assert_eq!(done["status"], "successful", "{done}");
}
