//! Upload -> execute -> poll -> results -> provenance over real HTTP, and the job endpoints
//! around it: listing, events, dismiss, capture deletion, processes, metrics.

use std::time::Duration;

use crate::support::{assert_problem, small, spawn_app, spawn_app_in};
use reqwest::StatusCode;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

const WAIT: Duration = Duration::from_secs(60);

#[tokio::test]
async fn upload_execute_poll_results_provenance() {
    let app = spawn_app(&[]);
    let f = small();
    let cal = app.post_calibration(&f.calibration).await;
    assert_eq!(cal.status(), StatusCode::CREATED);
    let location = cal.headers()["location"].to_str().unwrap().to_string();
    let cal: Value = cal.json().await.unwrap();
    let cal_id = cal["id"].as_str().unwrap();
    assert_eq!(location, app.url(&format!("/calibrations/{cal_id}")));
    // Derived values are stored.
    let stored = app.get_json(&location).await;
    assert_eq!(stored["calibration"]["psds"][1]["scale_px_per_v"], 5.0);
    assert_eq!(stored["calibration"]["psds"].as_array().unwrap().len(), 3);

    let meta = json!({"calibration_id": cal_id, "exposure_start_s": 0.0, "exposure_end_s": 0.2,
                      "tags": {"station": "kiruna", "flight": 7, "frame": 12}});
    let capture_id = app.capture_id(&f, meta).await;
    let capture = app.get_json(&format!("/captures/{capture_id}")).await;
    assert_eq!(capture["image"]["width"], 96);
    assert_eq!(capture["psd"]["samples"], 200);
    assert_eq!(capture["tags"]["flight"], 7);
    let image_sha = hex::encode(Sha256::digest(&f.image_png));
    assert_eq!(capture["image"]["sha256"], image_sha.as_str());

    let r = app
        .execute(
            "psf",
            json!({"inputs": {"capture": capture_id, "grid": 5, "model": "affine"}}),
        )
        .await;
    assert_eq!(r.status(), StatusCode::CREATED);
    assert_eq!(r.headers()["preference-applied"], "respond-async");
    let job_location = r.headers()["location"].to_str().unwrap().to_string();
    let status: Value = r.json().await.unwrap();
    let job_id = status["jobID"].as_str().unwrap().to_string();
    assert_eq!(job_location, app.url(&format!("/jobs/{job_id}")));
    assert_eq!(status["status"], "accepted");
    assert_eq!(status["processID"], "psf");

    // While not final, Retry-After is sent; once final it is not.
    let first = app.get(&job_location).await;
    let first_status: Value = {
        let has_retry = first.headers().contains_key("retry-after");
        let v: Value = first.json().await.unwrap();
        let final_ = ["successful", "failed"].contains(&v["status"].as_str().unwrap());
        assert_eq!(has_retry, !final_, "{v}");
        v
    };
    assert!(first_status["progress"].as_u64().unwrap() <= 100);
    let done = app.wait_final(&job_id, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    assert_eq!(done["progress"], 100);
    assert!(done["finished"].is_string() && done["started"].is_string());
    assert!(!app
        .get(&job_location)
        .await
        .headers()
        .contains_key("retry-after"));

    let results = app.get_json(&format!("/jobs/{job_id}/results")).await;
    for name in ["psf_grid.npy", "psf_grid.json", "psf_overlay.png"] {
        let link = &results[name];
        let file = app.get(link["href"].as_str().unwrap()).await;
        assert_eq!(file.status(), StatusCode::OK, "{name}");
        assert_eq!(
            file.headers()["content-type"],
            link["type"].as_str().unwrap()
        );
        let bytes = file.bytes().await.unwrap();
        assert_eq!(
            hex::encode(Sha256::digest(&bytes)),
            link["sha256"].as_str().unwrap(),
            "{name}"
        );
        assert_eq!(bytes.len() as u64, link["size"].as_u64().unwrap());
    }
    let grid: Value = app
        .get(results["psf_grid.json"]["href"].as_str().unwrap())
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(grid["grid_x"].as_array().unwrap().len(), 5);
    assert_eq!(grid["width"], 96);
    let overlay = app
        .get(results["psf_overlay.png"]["href"].as_str().unwrap())
        .await
        .bytes()
        .await
        .unwrap();
    let img = svdeblur::io::image::decode_image(&overlay, "overlay", &Default::default()).unwrap();
    assert_eq!((img.width, img.height), (96, 64));

    let p = &results["provenance"]["value"];
    assert_eq!(p["process"], "psf");
    assert_eq!(p["parameters"]["psf"]["grid"], 5);
    assert_eq!(p["inputs"]["image"]["sha256"], image_sha.as_str());
    assert_eq!(
        p["inputs"]["psd"]["sha256"],
        hex::encode(Sha256::digest(&f.psd_csv)).as_str()
    );
    assert_eq!(p["inputs"]["calibration"]["sha256"], cal["sha256"]);
    assert_eq!(p["software"]["version"], env!("CARGO_PKG_VERSION"));
    assert!(!p["software"]["git_commit"].as_str().unwrap().is_empty());
    for stage in ["load_s", "psf_s", "write_s", "store_s"] {
        assert!(
            p["timings_s"][stage].as_f64().unwrap() >= 0.0,
            "{stage}: {p}"
        );
    }
    assert_eq!(p["psf_grid"]["gx"], 5);
    assert!(
        p["psf_grid"]["max_extent_px"].as_f64().unwrap() > 2.0,
        "{p}"
    );
    assert_eq!(p["invalid_samples"], 0);
    assert!(p["fallbacks"]["fits"].is_object());
    assert!(p["warnings"].is_array());
    assert_eq!(
        p["outputs"]["psf_grid.npy"]["sha256"],
        results["psf_grid.npy"]["sha256"]
    );
    assert_eq!(
        &app.get_json(&format!("/jobs/{job_id}/provenance")).await,
        p
    );

    // The job list, filtered and paginated.
    let list = app.get_json("/jobs?status=successful").await;
    assert_eq!(list["jobs"][0]["jobID"], job_id.as_str());
    assert_eq!(
        app.get_json("/jobs?status=failed").await["jobs"]
            .as_array()
            .unwrap()
            .len(),
        0
    );
    assert_eq!(
        app.get_json("/jobs?processID=psf").await["jobs"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
    // A process that is not offered is named, not an empty list.
    let b = assert_problem(
        app.get("/jobs?processID=restore%20tv&limit=5").await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "processID", "{b}");
    let none = app.get_json("/jobs?processID=restore-lr&limit=5").await;
    assert_eq!(none["jobs"].as_array().unwrap().len(), 0);
    assert_eq!(
        none["links"][0]["href"],
        app.url("/jobs?limit=5&offset=0&processID=restore-lr")
    );
    let page = app.get_json("/jobs?limit=1").await;
    assert_eq!(page["jobs"].as_array().unwrap().len(), 1);
    assert!(page["links"]
        .as_array()
        .unwrap()
        .iter()
        .any(|l| l["rel"] == "next"));
    assert_problem(app.get("/jobs?status=done").await, StatusCode::BAD_REQUEST).await;
    assert_problem(app.get("/jobs?limit=0").await, StatusCode::BAD_REQUEST).await;

    // The event stream of a final job sends its state and ends.
    let events = app.get(&format!("/jobs/{job_id}/events")).await;
    assert_eq!(events.headers()["content-type"], "text/event-stream");
    let text = events.text().await.unwrap();
    assert!(
        text.contains("event: status") && text.contains("\"successful\""),
        "{text}"
    );

    // Metrics count it.
    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert!(
        metrics.contains("svdeblur_jobs{status=\"successful\"} 1"),
        "{metrics}"
    );
    assert!(
        metrics.contains(
            "svdeblur_job_duration_seconds_count{process=\"psf\",outcome=\"successful\"} 1"
        ),
        "{metrics}"
    );
    assert!(
        metrics.contains("svdeblur_jobs_finished_total{process=\"psf\",outcome=\"successful\"} 1"),
        "{metrics}"
    );
    assert!(metrics.contains("svdeblur_queue_depth 0"), "{metrics}");
}

#[tokio::test]
async fn queued_jobs_can_be_dismissed_and_captures_deleted_only_when_unused() {
    // No worker: jobs stay queued.
    let app = spawn_app(&["--workers", "0"]);
    let f = small();
    let cal_id = app.calibration_id(&f.calibration).await;
    let capture_id = app.capture_id(&f, json!({"calibration_id": cal_id})).await;
    let job_id = app.job_id("psf", json!({"capture": capture_id})).await;
    assert_eq!(
        app.get_json(&format!("/jobs/{job_id}")).await["status"],
        "accepted"
    );
    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert!(metrics.contains("svdeblur_queue_depth 1"), "{metrics}");
    assert_problem(
        app.get(&format!("/jobs/{job_id}/results")).await,
        StatusCode::NOT_FOUND,
    )
    .await;

    let busy = assert_problem(
        app.delete(&format!("/captures/{capture_id}")).await,
        StatusCode::CONFLICT,
    )
    .await;
    assert!(
        busy["detail"]
            .as_str()
            .unwrap()
            .contains("1 unfinished job"),
        "{busy}"
    );

    let r = app.delete(&format!("/jobs/{job_id}")).await;
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "dismissed");
    assert_eq!(
        app.get_json(&format!("/jobs/{job_id}")).await["status"],
        "dismissed"
    );
    assert_problem(
        app.get(&format!("/jobs/{job_id}/results")).await,
        StatusCode::GONE,
    )
    .await;
    assert_problem(app.delete("/jobs/nope").await, StatusCode::NOT_FOUND).await;

    let sha = app.get_json(&format!("/captures/{capture_id}")).await["image"]["sha256"]
        .as_str()
        .unwrap()
        .to_string();
    let image_blob = app.data_dir.join("blobs/sha256").join(&sha[..2]).join(&sha);
    assert!(image_blob.exists());
    assert_eq!(
        app.delete(&format!("/captures/{capture_id}"))
            .await
            .status(),
        StatusCode::NO_CONTENT
    );
    // Its blobs go with it (nothing else refers to them).
    assert!(!image_blob.exists());
    assert_problem(
        app.get(&format!("/captures/{capture_id}")).await,
        StatusCode::NOT_FOUND,
    )
    .await;
    assert_problem(
        app.delete(&format!("/captures/{capture_id}")).await,
        StatusCode::NOT_FOUND,
    )
    .await;
}

#[tokio::test]
async fn a_running_job_stops_when_dismissed() {
    // One worker, and a restoration of many solver steps on a large frame: it would hold the
    // worker for minutes if the dismissal did not stop it.
    let app = spawn_app(&["--workers", "1"]);
    let f = crate::support::fixture(1024, 768, 4000, 40.0);
    let cal_id = app.calibration_id(&f.calibration).await;
    let capture_id = app.capture_id(&f, json!({"calibration_id": cal_id})).await;
    let job_id = app
        .job_id(
            "restore-tv",
            json!({"capture": capture_id, "grid": 64, "options": {"iterations": 100}}),
        )
        .await;
    // Dismissed while the solver runs.
    app.wait_field(&job_id, "stage", "tv", WAIT).await;
    let r = app.delete(&format!("/jobs/{job_id}")).await;
    assert_eq!(r.status(), StatusCode::OK);
    // The worker stops it at its next check and is free for the next job.
    let next = app
        .job_id("psf", json!({"capture": capture_id, "grid": 3}))
        .await;
    let done = app.wait_final(&next, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    assert_eq!(
        app.get_json(&format!("/jobs/{job_id}")).await["status"],
        "dismissed"
    );
    let log = app.log();
    assert!(
        log.lines()
            .any(|l| l.contains("job stopped: dismissed") && l.contains(&job_id)),
        "{log}"
    );
    assert!(!log.contains("job result dropped"), "{log}");
}

#[tokio::test]
async fn the_job_list_takes_the_ogc_type_and_comma_separated_lists() {
    // No worker: jobs stay where they are put.
    let app = spawn_app(&["--workers", "0"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let psf = app.job_id("psf", json!({"capture": capture})).await;
    let tv = app.job_id("restore-tv", json!({"capture": capture})).await;
    assert_eq!(
        app.delete(&format!("/jobs/{psf}")).await.status(),
        StatusCode::OK
    );
    let ids = |list: &Value| -> Vec<String> {
        list["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|j| j["jobID"].as_str().unwrap().to_string())
            .collect()
    };
    let both = vec![tv.clone(), psf.clone()];
    for (query, expected) in [
        ("type=process", both.clone()),
        ("type=process&status=accepted", vec![tv.clone()]),
        ("status=accepted,dismissed", both.clone()),
        ("status=dismissed", vec![psf.clone()]),
        ("processID=psf,restore-tv", both.clone()),
        ("processID=restore-tv,restore-lr", vec![tv.clone()]),
        ("status=running,accepted&processID=psf", vec![]),
    ] {
        let list = app.get_json(&format!("/jobs?{query}")).await;
        assert_eq!(ids(&list), expected, "{query}: {list}");
    }
    // Every job here is an OGC process job: another type, or an empty value, is named.
    for (query, named) in [
        ("type=wps", "type"),
        ("status=", "status"),
        ("type=", "type"),
    ] {
        let b = assert_problem(
            app.get(&format!("/jobs?{query}")).await,
            StatusCode::BAD_REQUEST,
        )
        .await;
        assert_eq!(b["location"], named, "{query}: {b}");
    }
    // The filter is kept in the paging links.
    let page = app
        .get_json("/jobs?type=process&status=accepted,dismissed&limit=1")
        .await;
    let hrefs: Vec<&str> = page["links"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["href"].as_str().unwrap())
        .collect();
    assert_eq!(
        hrefs,
        [
            app.url("/jobs?limit=1&offset=0&status=accepted,dismissed&type=process"),
            app.url("/jobs?limit=1&offset=1&status=accepted,dismissed&type=process")
        ]
    );
    // A bad value is named.
    let b = assert_problem(
        app.get("/jobs?status=accepted,finished").await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "status", "{b}");
    assert!(b["detail"].as_str().unwrap().contains("'finished'"), "{b}");
}

#[tokio::test]
async fn processes_are_described_and_every_restoration_runs_end_to_end() {
    let app = spawn_app(&[]);
    let landing = app.get_json("/").await;
    let rels: Vec<&str> = landing["links"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["rel"].as_str().unwrap())
        .collect();
    for rel in [
        "service-desc",
        "service-doc",
        "http://www.opengis.net/def/rel/ogc/1.0/conformance",
        "http://www.opengis.net/def/rel/ogc/1.0/processes",
        "http://www.opengis.net/def/rel/ogc/1.0/job-list",
    ] {
        assert!(rels.contains(&rel), "{rel}: {landing}");
    }
    let conformance = app.get_json("/conformance").await;
    let classes = conformance["conformsTo"].as_array().unwrap();
    for c in ["core", "json", "oas30", "job-list", "dismiss", "callback"] {
        assert!(
            classes
                .iter()
                .any(|u| u.as_str().unwrap().ends_with(&format!("/conf/{c}"))),
            "{c}"
        );
    }
    let list = app.get_json("/processes").await;
    let ids: Vec<&str> = list["processes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["id"].as_str().unwrap())
        .collect();
    assert_eq!(
        ids,
        [
            "psf",
            "restore-tv",
            "restore-lr",
            "restore-lr-pixel",
            "restore-tv-pixel"
        ]
    );
    let psf = app.get_json("/processes/psf").await;
    assert_eq!(psf["jobControlOptions"][0], "async-execute");
    // The grid is chosen from the blur unless fixed: the tolerance has the default.
    assert!(psf["inputs"]["grid"]["schema"].get("default").is_none());
    assert_eq!(psf["inputs"]["psf_tolerance"]["schema"]["default"], 0.45);
    // A stored capture, or its files given in the request (inputs::).
    assert_eq!(psf["inputs"]["capture"]["minOccurs"], 0);
    assert_eq!(
        psf["inputs"]["image"]["schema"]["properties"]["href"]["type"],
        "string"
    );
    assert!(psf["outputs"]["psf_overlay.png"].is_object());
    let tv = app.get_json("/processes/restore-tv").await;
    assert!(tv["inputs"]["options"].is_object() && tv["outputs"]["restored.tiff"].is_object());
    assert_problem(app.get("/processes/sharpen").await, StatusCode::NOT_FOUND).await;
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    // Bad solver options are refused at submission, naming the option.
    for (options, names) in [
        (json!({"iterations": 0}), "options.iterations"),
        (json!({"lambda": -1.0}), "options.lambda"),
        (json!({"sharpness": 3}), "options.sharpness"),
    ] {
        let body = assert_problem(
            app.execute(
                "restore-tv",
                json!({"inputs": {"capture": capture, "options": options}}),
            )
            .await,
            StatusCode::BAD_REQUEST,
        )
        .await;
        assert_eq!(body["location"], names, "{body}");
    }
    for (p, options) in [
        ("restore-tv", json!({"iterations": 3})),
        ("restore-lr", json!({"iterations": 5})),
        ("restore-lr-pixel", json!({"iterations": 3, "tile": 16})),
        ("restore-tv-pixel", json!({"iterations": 2})),
    ] {
        let job = app
            .job_id(
                p,
                json!({"capture": capture, "grid": 3, "options": options}),
            )
            .await;
        let done = app.wait_final(&job, WAIT).await;
        assert_eq!(done["status"], "successful", "{p}: {done}");
        let results = app.get_json(&format!("/jobs/{job}/results")).await;
        let tiff = app
            .get(results["restored.tiff"]["href"].as_str().unwrap())
            .await
            .bytes()
            .await
            .unwrap();
        let restored =
            svdeblur::io::image::decode_image(&tiff, "restored.tiff", &Default::default()).unwrap();
        assert_eq!((restored.width, restored.height), (96, 64));
        assert!(restored.channels[0].iter().all(|v| v.is_finite()));
        let report = app.job_report(&job).await;
        let method = p.trim_start_matches("restore-");
        assert_eq!(report["method"], method, "{report}");
        let provenance = app.get_json(&format!("/jobs/{job}/provenance")).await;
        assert_eq!(provenance["solver"]["method"], method);
        assert!(
            provenance["solver"]["operator_pairs"].as_u64().unwrap() > 0,
            "{provenance}"
        );
        // The time inside the operator's applications, measured by the solver: a timing of
        // its own, part of the solver's.
        let timing = |stage: &str| {
            provenance["solver"]["timings"]
                .as_array()
                .unwrap()
                .iter()
                .find(|t| t["stage"] == stage)
                .map(|t| t["seconds"].as_f64().unwrap())
        };
        let operator = timing(svdeblur::pipeline::SOLVER_OPERATOR_STAGE).unwrap();
        let solver = timing(method).unwrap();
        assert!(operator > 0.0 && operator <= solver, "{provenance}");
    }
}

#[tokio::test]
async fn a_grid_chosen_for_a_psf_tolerance_and_the_hyper_laplacian_prior_are_reported() {
    let app = spawn_app(&[]);
    let f = small();
    let cal_id = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal_id})).await;
    let job = app
        .job_id(
            "restore-tv",
            json!({"capture": capture, "psf_tolerance": 0.3, "prior": "hyper-laplacian",
                   "alpha": 0.6, "iterations": 3}),
        )
        .await;
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    let report = app.job_report(&job).await;
    let choice = &report["psf"]["choice"];
    assert_eq!(choice["tolerance"], 0.3, "{report}");
    assert_eq!(choice["met"], true, "{report}");
    assert!(choice["error"]["max"].as_f64().unwrap() <= 0.3, "{report}");
    assert_eq!(choice["error"]["grid"], report["psf"]["gx"], "{report}");
    assert_eq!(report["prior"], "hyper-laplacian", "{report}");
    assert_eq!(report["alpha"], 0.6, "{report}");
    assert!(report["prior_weight"].as_f64().unwrap() > 0.0, "{report}");
    let provenance = app.get_json(&format!("/jobs/{job}/provenance")).await;
    assert_eq!(provenance["psf_grid"]["choice"], *choice, "{provenance}");
    assert!(
        provenance["timings_s"]["psf_grid_choice_s"]
            .as_f64()
            .unwrap()
            >= 0.0,
        "{provenance}"
    );
    // A tolerance beside a fixed grid is refused, naming the input.
    let body = assert_problem(
        app.execute(
            "restore-tv",
            json!({"inputs": {"capture": capture, "grid": 5, "psf_tolerance": 0.3}}),
        )
        .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert!(body.to_string().contains("psf_tolerance"), "{body}");
}

#[tokio::test]
async fn inputs_over_their_bounds_and_an_oversized_calibration_are_refused_naming_them() {
    let app = spawn_app(&[]);
    let f = small();
    let cal_id = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal_id})).await;
    for (process, inputs, field) in [
        (
            "restore-lr",
            json!({"iterations": 1_000_000_000u64}),
            "iterations",
        ),
        ("restore-tv", json!({"iterations": 101}), "iterations"),
        ("restore-lr-pixel", json!({"tile": 1e18}), "tile"),
        ("restore-tv", json!({"lambda": 1e9}), "lambda"),
    ] {
        let mut all = inputs.as_object().unwrap().clone();
        all.insert("capture".into(), json!(capture));
        let body = assert_problem(
            app.execute(process, json!({ "inputs": all })).await,
            StatusCode::BAD_REQUEST,
        )
        .await;
        assert!(
            body.to_string().contains(field),
            "{process} {inputs}: {body}"
        );
    }
    let mut cal: Value = serde_json::from_str(&f.calibration).unwrap();
    cal["image"]["width"] = 4_000_000_000u64.into();
    let r = app.post_calibration(&cal.to_string()).await;
    assert!(r.status().is_client_error(), "{}", r.status());
    let body: Value = r.json().await.unwrap();
    assert!(body.to_string().contains("image"), "{body}");
    assert!(body.to_string().contains("32768"), "{body}");
}

#[tokio::test]
async fn a_failed_job_records_a_clear_message_and_the_server_goes_on() {
    let app = spawn_app(&[]);
    let f = small().with_dark_psd();
    let cal_id = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal_id})).await;
    let job = app.job_id("psf", json!({"capture": capture})).await;
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "failed", "{done}");
    let message = done["message"].as_str().unwrap();
    assert!(message.starts_with("motion:"), "{message}");
    let b = assert_problem(
        app.get(&format!("/jobs/{job}/results")).await,
        StatusCode::CONFLICT,
    )
    .await;
    assert!(b["detail"].as_str().unwrap().contains(message), "{b}");
    assert_eq!(app.get("/healthz").await.status(), StatusCode::OK);
    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert!(
        metrics.contains("svdeblur_jobs{status=\"failed\"} 1"),
        "{metrics}"
    );
    assert!(
        metrics.contains("svdeblur_jobs_finished_total{process=\"psf\",outcome=\"failed\"} 1"),
        "{metrics}"
    );
}

#[tokio::test]
async fn higher_priority_jobs_run_first_then_fifo() {
    // Queue with no worker, then restart with one: the claim order is the queue's order.
    let dir = tempfile::tempdir().unwrap();
    let app = crate::support::spawn_app_in(dir.path(), &["--workers", "0"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let mut queued = Vec::new();
    for priority in [0, 0, 5] {
        let r = app
            .execute(
                "psf",
                json!({"inputs": {"capture": capture, "grid": 2}, "priority": priority}),
            )
            .await;
        assert_eq!(r.status(), StatusCode::CREATED);
        queued.push(
            r.json::<Value>().await.unwrap()["jobID"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    drop(app);
    let app = crate::support::spawn_app_in(dir.path(), &["--workers", "1"]);
    let mut started = Vec::new();
    for id in &queued {
        let done = app.wait_final(id, WAIT).await;
        assert_eq!(done["status"], "successful", "{done}");
        assert_eq!(done["attempts"], 1, "{done}");
        started.push(done["started"].as_str().unwrap().to_string());
    }
    // RFC 3339 UTC strings of one format compare as times.
    assert!(
        started[2] < started[0] && started[0] < started[1],
        "{started:?}"
    );
}

#[tokio::test]
async fn retention_deletes_finished_jobs_and_their_blobs() {
    let app = spawn_app(&["--retention-seconds", "1"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");
    let results = app.get_json(&format!("/jobs/{job}/results")).await;
    let blob = |sha: &str| app.data_dir.join("blobs/sha256").join(&sha[..2]).join(sha);
    let npy = blob(results["psf_grid.npy"]["sha256"].as_str().unwrap());
    assert!(npy.exists());
    let start = std::time::Instant::now();
    while app.get(&format!("/jobs/{job}")).await.status() != StatusCode::NOT_FOUND {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "job never purged"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let start = std::time::Instant::now();
    while npy.exists() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "result blob never deleted"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // The capture and its blobs stay.
    let c = app.get_json(&format!("/captures/{capture}")).await;
    assert!(blob(c["image"]["sha256"].as_str().unwrap()).exists());
}

#[tokio::test]
async fn the_event_stream_follows_a_job_until_it_is_final() {
    let app = spawn_app(&[]);
    let big = crate::support::fixture(1024, 768, 4000, 40.0);
    let cal = app.calibration_id(&big.calibration).await;
    let capture = app.capture_id(&big, json!({"calibration_id": cal})).await;
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 64}))
        .await;
    let text = app
        .get(&format!("/jobs/{job}/events"))
        .await
        .text()
        .await
        .unwrap();
    let statuses: Vec<Value> = text
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .map(|d| serde_json::from_str::<Value>(d).unwrap())
        .collect();
    let names: Vec<&str> = statuses
        .iter()
        .map(|s| s["status"].as_str().unwrap())
        .collect();
    assert!(names.contains(&"running"), "{names:?}");
    assert_eq!(names.last(), Some(&"successful"), "{names:?}");
    let progress: Vec<u64> = statuses
        .iter()
        .map(|s| s["progress"].as_u64().unwrap())
        .collect();
    assert!(progress.windows(2).all(|w| w[0] <= w[1]), "{progress:?}");
}

#[tokio::test]
async fn the_job_list_filters_by_creation_time_and_duration() {
    // One worker runs the first job to its end; the others are queued on the same data behind
    // a server without workers, so they never start.
    let mut first = spawn_app(&[]);
    let app = &first;
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let ran = app
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    let done = app.wait_final(&ran, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    assert!(first.terminate());
    let app = spawn_app_in(&first.data_dir, &["--workers", "0"]);
    let mut jobs = vec![ran.clone()];
    let mut created = vec![done["created"].as_str().unwrap().to_string()];
    for _ in 0..3 {
        tokio::time::sleep(Duration::from_millis(20)).await;
        let id = app.job_id("psf", json!({"capture": capture})).await;
        created.push(
            app.get_json(&format!("/jobs/{id}")).await["created"]
                .as_str()
                .unwrap()
                .into(),
        );
        jobs.push(id);
    }
    let ids = |list: &Value| -> Vec<String> {
        list["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|j| j["jobID"].as_str().unwrap().to_string())
            .collect()
    };
    let newest_first =
        |idx: &[usize]| -> Vec<String> { idx.iter().rev().map(|&i| jobs[i].clone()).collect() };
    let enc = |s: &str| s.replace('+', "%2B").replace(':', "%3A");
    for (datetime, expected) in [
        (
            format!("{}/{}", created[1], created[2]),
            newest_first(&[1, 2]),
        ),
        (format!("{}/..", created[2]), newest_first(&[2, 3])),
        (format!("../{}", created[1]), newest_first(&[0, 1])),
        (format!("/{}", created[0]), newest_first(&[0])),
        (created[3].clone(), newest_first(&[3])),
        (
            "2000-01-01T00:00:00Z/2000-01-02T00:00:00+01:00".into(),
            vec![],
        ),
    ] {
        let list = app
            .get_json(&format!("/jobs?datetime={}", enc(&datetime)))
            .await;
        assert_eq!(ids(&list), expected, "datetime={datetime}: {list}");
    }
    // Only the job that ran has a duration (a PSF job on this capture takes well under 60 s).
    for (query, expected) in [
        ("minDuration=0", newest_first(&[0])),
        ("maxDuration=60", newest_first(&[0])),
        ("minDuration=60", vec![]),
        (
            "minDuration=0&maxDuration=60&status=successful&processID=psf",
            newest_first(&[0]),
        ),
        ("minDuration=0&status=accepted", vec![]),
        // A reversed range is empty, not an error.
        ("minDuration=5&maxDuration=1", vec![]),
        ("datetime=2026-12-18T10:00:00Z/2026-12-17T10:00:00Z", vec![]),
    ] {
        let list = app.get_json(&format!("/jobs?{query}")).await;
        assert_eq!(ids(&list), expected, "{query}: {list}");
    }
    // Paging counts the matching jobs, and its links keep the filter.
    let query = format!("datetime={}/..&status=accepted&limit=1", enc(&created[1]));
    let page = app.get_json(&format!("/jobs?{query}&offset=1")).await;
    assert_eq!(ids(&page), newest_first(&[2]), "{page}");
    let next = page["links"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["rel"] == "next")
        .unwrap();
    let href = next["href"].as_str().unwrap();
    assert!(
        href.contains(&format!("datetime={}%2F..", enc(&created[1]))),
        "{href}"
    );
    assert_eq!(ids(&app.get_json(href).await), newest_first(&[1]));

    // A malformed value is a 400 naming its parameter.
    for (query, named) in [
        ("datetime=yesterday", "datetime"),
        ("datetime=2026-12-18T10:00:00", "datetime"),
        ("datetime=..", "datetime"),
        ("minDuration=-1", "minDuration"),
        ("maxDuration=soon", "maxDuration"),
    ] {
        let b = assert_problem(
            app.get(&format!("/jobs?{query}")).await,
            StatusCode::BAD_REQUEST,
        )
        .await;
        assert_eq!(
            (b["source"].as_str(), b["location"].as_str()),
            (Some("query"), Some(named)),
            "{query}: {b}"
        );
    }
}
