//! The operator page (`/jobs?f=html`, `/jobs/{id}?f=html`) in headless Chromium, driven over
//! WebDriver by chromedriver: the job list loads and lists a job, progress moves from the live
//! event stream during a running job, the blurred and restored images and the PSF overlay
//! render, zoom and pan move both images together, dismiss stops a job, and with station
//! tokens the page signs in with one. These tests need Debian's `chromium` and
//! `chromium-driver` (`.ci/run` installs them) and fail, saying how to install them, without.
//! Screenshots land in `target/ci-artifacts/page/`. The previews and the page's headers are
//! checked over plain HTTP too.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use reqwest::StatusCode;
use serde_json::{json, Value};

use crate::support::{assert_problem, create_token, fixture, small, spawn_app, spawn_app_in};

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
const WAIT: Duration = Duration::from_secs(120);

/// A headless Chromium under its own chromedriver, with a fresh profile.
struct Browser {
    client: Client,
    driver: Child,
    _profile: tempfile::TempDir,
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl Browser {
    async fn start() -> Browser {
        for binary in [CHROMIUM, CHROMEDRIVER] {
            assert!(
                Path::new(binary).exists(),
                "{binary} is missing: the operator page's tests (tests/api/page.rs) run Debian's \
                 headless Chromium; install it with `apt-get install -y chromium chromium-driver` \
                 (.ci/run does when it is missing)"
            );
        }
        let port = free_port();
        let driver = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let started = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "chromedriver did not listen"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let profile = tempfile::tempdir().unwrap();
        // The machine's network is closed: Chromium must not try its background connections.
        let args = [
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            "--window-size=1400,1200",
        ]
        .iter()
        .map(|a| a.to_string())
        .chain([format!("--user-data-dir={}", profile.path().display())])
        .collect::<Vec<_>>();
        let mut capabilities = serde_json::Map::new();
        capabilities.insert(
            "goog:chromeOptions".into(),
            json!({ "binary": CHROMIUM, "args": args }),
        );
        let client = ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
            .capabilities(capabilities)
            .connect(&format!("http://127.0.0.1:{port}"))
            .await
            .expect("a Chromium session starts");
        Browser {
            client,
            driver,
            _profile: profile,
        }
    }

    async fn goto(&self, url: &str) {
        self.client.goto(url).await.expect("the page loads");
    }

    /// The value of a JS expression.
    async fn js(&self, expression: &str) -> Value {
        self.client
            .execute(&format!("return {expression};"), vec![])
            .await
            .unwrap_or_else(|e| panic!("{expression}: {e}"))
    }

    /// Waits until `expression` is true.
    async fn wait_for(&self, expression: &str) {
        let started = Instant::now();
        loop {
            if self.js(expression).await == Value::Bool(true) {
                return;
            }
            if started.elapsed() > WAIT {
                self.screenshot("timeout").await;
                let error = self
                    .js("document.getElementById('error').textContent")
                    .await;
                panic!("never true: {expression} (the page's error: {error})");
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Saves a screenshot as `target/ci-artifacts/page/{name}.png`.
    async fn screenshot(&self, name: &str) -> PathBuf {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/ci-artifacts/page");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(format!("{name}.png"));
        std::fs::write(&path, self.client.screenshot().await.expect("screenshot")).unwrap();
        path
    }

    /// Answers the page's `confirm()` with OK, once it is up.
    async fn accept_dialog(&self) {
        let started = Instant::now();
        while self.client.accept_alert().await.is_err() {
            assert!(started.elapsed() < Duration::from_secs(10), "no dialog");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    async fn close(mut self) {
        let _ = self.client.clone().close().await;
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.driver.kill();
    }
}

/// The CSS transform of element `id`.
fn transform_of(id: &str) -> String {
    format!("document.getElementById('{id}').style.transform")
}

#[tokio::test]
async fn the_page_and_the_previews_over_http() {
    let app = spawn_app(&[]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = app
        .job_id("restore-tv", json!({"capture": capture, "grid": 3}))
        .await;

    // The page, for f=html and for a browser's Accept, with a policy allowing no other origin.
    for (path, accept) in [
        ("/jobs?f=html".to_string(), "*/*"),
        (format!("/jobs/{job}?f=html"), "*/*"),
        (
            "/jobs".to_string(),
            "text/html,application/xhtml+xml,*/*;q=0.8",
        ),
    ] {
        let r = app
            .client
            .get(app.url(&path))
            .header("accept", accept)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{path}");
        assert_eq!(r.headers()["content-type"], "text/html; charset=utf-8");
        let csp = r.headers()["content-security-policy"].to_str().unwrap();
        assert!(csp.starts_with("default-src 'none'"), "{csp}");
        assert!(!csp.contains("http") && !csp.contains("unsafe"), "{csp}");
        let html = r.text().await.unwrap();
        assert!(html.contains("<title>svdeblur operator</title>"), "{path}");
        assert!(!html.contains("http://") && !html.contains("https://"));
    }
    // f=json stays the JSON; any other f is a problem naming it.
    assert_eq!(
        app.get(&format!("/jobs/{job}?f=json")).await.status(),
        StatusCode::OK
    );
    for path in ["/jobs?f=xml".to_string(), format!("/jobs/{job}?f=xml")] {
        let b = assert_problem(app.get(&path).await, StatusCode::BAD_REQUEST).await;
        assert_eq!(b["source"], "query", "{b}");
        assert!(b.to_string().contains("f must be json"), "{b}");
    }

    // Previews: 8-bit PNGs within the size asked for.
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    for (which, size, expected) in [
        ("blurred", "", (96, 64)),
        ("restored", "", (96, 64)),
        ("blurred", "?size=40", (32, 22)),
    ] {
        let r = app.get(&format!("/jobs/{job}/preview/{which}{size}")).await;
        assert_eq!(r.status(), StatusCode::OK, "{which}{size}");
        assert_eq!(r.headers()["content-type"], "image/png");
        let bytes = r.bytes().await.unwrap();
        let png = image::load_from_memory(&bytes).expect("a PNG");
        assert_eq!((png.width(), png.height()), expected, "{which}{size}");
        assert_eq!(png.color(), image::ColorType::L8, "{which}{size}");
    }
    let b = assert_problem(
        app.get(&format!("/jobs/{job}/preview/sharp")).await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["source"], "path", "{b}");
    let b = assert_problem(
        app.get(&format!("/jobs/{job}/preview/blurred?size=5"))
            .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert!(b.to_string().contains("size"), "{b}");
    assert_problem(
        app.get("/jobs/nope/preview/blurred").await,
        StatusCode::NOT_FOUND,
    )
    .await;
    // A PSF job restores no image.
    let psf = app
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    app.wait_final(&psf, WAIT).await;
    assert_problem(
        app.get(&format!("/jobs/{psf}/preview/restored")).await,
        StatusCode::NOT_FOUND,
    )
    .await;
}

#[tokio::test]
async fn the_page_lists_jobs_and_shows_a_restoration_side_by_side() {
    let app = spawn_app(&[]);
    let f = fixture(192, 128, 200, 6.0);
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = app
        .job_id("restore-tv", json!({"capture": capture, "quality": "fast"}))
        .await;
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");

    let browser = Browser::start().await;
    browser.goto(&app.url("/jobs?f=html")).await;
    let row = format!("document.querySelector('tr[data-job=\"{job}\"]')");
    browser.wait_for(&format!("{row} !== null")).await;
    assert_eq!(
        browser
            .js(&format!("{row}.querySelector('.status').textContent"))
            .await,
        "successful"
    );
    assert_eq!(
        browser
            .js(&format!(
                "{row}.querySelector('.progress span').textContent"
            ))
            .await,
        "100 %"
    );
    // The preset's expected time.
    let expected = browser
        .js(&format!("{row}.querySelector('.expected').textContent"))
        .await;
    assert!(
        expected.as_str().unwrap().ends_with(" s (fast)"),
        "{expected}"
    );
    assert_eq!(
        browser.js("document.getElementById('signin').hidden").await,
        true,
        "open mode needs no sign-in"
    );
    browser.screenshot("jobs").await;

    // The job's page, from its link.
    browser
        .client
        .find(Locator::Css(&format!("tr[data-job=\"{job}\"] a")))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    for id in ["blurred", "restored", "overlay"] {
        browser
            .wait_for(&format!(
                "document.getElementById('{id}').complete && document.getElementById('{id}').naturalWidth > 0"
            ))
            .await;
    }
    browser
        .wait_for("document.querySelector('#report table') !== null && document.querySelector('#provenance table') !== null")
        .await;
    let provenance = browser
        .js("document.getElementById('provenance').textContent")
        .await;
    assert!(
        provenance.as_str().unwrap().contains("restore-tv"),
        "{provenance}"
    );
    assert_eq!(
        browser
            .js("document.getElementById('job-state').textContent")
            .await,
        "successful"
    );
    assert_eq!(
        browser.js("location.pathname").await,
        format!("/jobs/{job}")
    );
    browser.screenshot("job").await;
    browser
        .js("(document.getElementById('overlay').scrollIntoView(), true)")
        .await;
    browser.screenshot("job-overlay-report").await;
    browser.js("(window.scrollTo(0, 0), true)").await;

    // Zoom, then pan: both images move together.
    browser
        .client
        .find(Locator::Id("zoom-in"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let zoomed = browser.js(&transform_of("blurred")).await;
    assert!(zoomed.as_str().unwrap().contains("scale(1.5)"), "{zoomed}");
    assert_eq!(browser.js(&transform_of("restored")).await, zoomed);
    browser
        .js("(() => {
                const port = document.querySelector('.viewport');
                const box = port.getBoundingClientRect();
                const at = (type, dx, dy) => port.dispatchEvent(new PointerEvent(type, {
                    bubbles: true, pointerId: 1, clientX: box.left + box.width / 2 + dx,
                    clientY: box.top + box.height / 2 + dy }));
                at('pointerdown', 0, 0); at('pointermove', -40, -30); at('pointerup', -40, -30);
                return true;
            })()")
        .await;
    let panned = browser.js(&transform_of("blurred")).await;
    assert_ne!(panned, zoomed, "the drag moved the view");
    assert_eq!(browser.js(&transform_of("restored")).await, panned);
    browser.screenshot("job-zoomed").await;
    browser.close().await;
}

#[tokio::test]
async fn progress_moves_live_and_dismiss_stops_the_job() {
    // One worker and a long restoration of a large frame: it runs for minutes if not dismissed.
    let app = spawn_app(&["--workers", "1"]);
    let f = fixture(1024, 768, 4000, 40.0);
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = app
        .job_id(
            "restore-tv",
            json!({"capture": capture, "grid": 64, "options": {"iterations": 100}}),
        )
        .await;

    let browser = Browser::start().await;
    browser.goto(&app.url(&format!("/jobs/{job}?f=html"))).await;
    // The page reads the status once, then only from the event stream: two different
    // (progress, stage) of the running job seen on the page came from the stream.
    let started = Instant::now();
    let mut seen: Vec<Value> = Vec::new();
    loop {
        let now = browser
            .js("[document.getElementById('job-state').textContent, document.getElementById('job-progress').textContent, document.getElementById('job-stage').textContent]")
            .await;
        if now[0] == "running" && !seen.contains(&now) {
            seen.push(now);
        }
        if seen.len() >= 2 {
            break;
        }
        assert!(
            started.elapsed() < WAIT,
            "the page showed no progress: {seen:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    browser
        .wait_for("document.getElementById('blurred').naturalWidth > 0")
        .await;
    browser.screenshot("running").await;

    browser
        .client
        .find(Locator::Id("dismiss"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    browser.accept_dialog().await;
    browser
        .wait_for("document.getElementById('job-state').textContent === 'dismissed'")
        .await;
    assert_eq!(
        app.get_json(&format!("/jobs/{job}")).await["status"],
        "dismissed"
    );
    assert_eq!(
        browser
            .js("document.getElementById('dismiss').disabled")
            .await,
        true
    );
    browser.screenshot("dismissed").await;
    browser.close().await;
}

#[tokio::test]
async fn with_station_tokens_the_page_signs_in_with_one() {
    let dir = tempfile::tempdir().unwrap();
    let token = create_token(dir.path(), "kiruna");
    let app = spawn_app_in(dir.path(), &[]);
    // The list is refused without the token; the page itself is not.
    assert_problem(app.get("/jobs").await, StatusCode::UNAUTHORIZED).await;
    assert_eq!(app.get("/jobs?f=html").await.status(), StatusCode::OK);
    let a = app.with_token(&token);
    let f = small();
    let cal = a.calibration_id(&f.calibration).await;
    let capture = a.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = a
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    a.wait_final(&job, WAIT).await;

    let browser = Browser::start().await;
    browser.goto(&a.url("/jobs?f=html")).await;
    browser
        .wait_for("document.getElementById('signin').hidden === false")
        .await;
    assert_eq!(
        browser
            .js("document.querySelector('#jobs tbody').rows.length")
            .await,
        0
    );
    browser.screenshot("signin").await;

    // An unknown token is refused, and the form says so.
    let sign_in = |token: String| {
        let client = browser.client.clone();
        async move {
            client
                .find(Locator::Id("token"))
                .await
                .unwrap()
                .send_keys(&token)
                .await
                .unwrap();
            client
                .find(Locator::Css("#signin button"))
                .await
                .unwrap()
                .click()
                .await
                .unwrap();
        }
    };
    sign_in("svd_forged".into()).await;
    browser
        .wait_for("document.getElementById('signin-reason').textContent.includes('does not know')")
        .await;

    sign_in(token.clone()).await;
    let row = format!("document.querySelector('tr[data-job=\"{job}\"]')");
    browser.wait_for(&format!("{row} !== null")).await;
    assert_eq!(
        browser.js("document.getElementById('signin').hidden").await,
        true
    );
    let url = browser.client.current_url().await.unwrap();
    assert!(!url.as_str().contains(&token), "{url}");
    browser.screenshot("signed-in").await;

    // The job page reads with the token too.
    browser.goto(&a.url(&format!("/jobs/{job}?f=html"))).await;
    browser
        .wait_for("document.getElementById('job-state').textContent === 'successful'")
        .await;
    browser
        .wait_for("document.getElementById('overlay').naturalWidth > 0")
        .await;
    assert!(
        !a.log().contains(&token),
        "the token reached the server's log"
    );
    browser.close().await;
}
