//! Requests axum itself refuses — a path parameter that does not decode, an unknown route (also
//! under the Swagger UI), a method a resource does not take, a bad query or body — get RFC 9457
//! problems naming what was wrong, like every other 4xx.

use crate::support::{assert_problem, spawn_app};
use reqwest::{Method, StatusCode};

#[tokio::test]
async fn requests_axum_refuses_get_problems_naming_what_was_wrong() {
    let app = spawn_app(&["--workers", "0"]);
    let send = |method: Method, path: &str| app.client.request(method, app.url(path)).send();

    // Path parameters that are not UTF-8 once decoded: the parameter is named.
    for (path, param) in [
        ("/captures/%FF", "id"),
        ("/calibrations/%FF", "id"),
        ("/processes/%FF", "id"),
        ("/jobs/%FF", "id"),
        ("/jobs/x/results/%FF", "name"),
    ] {
        let b = assert_problem(app.get(path).await, StatusCode::BAD_REQUEST).await;
        assert_eq!(b["source"], "path", "{path}: {b}");
        assert_eq!(b["location"], param, "{path}: {b}");
        assert!(
            b["detail"]
                .as_str()
                .unwrap()
                .contains(&format!("`{param}`")),
            "{path}: {b}"
        );
    }
    let b = assert_problem(
        send(Method::DELETE, "/captures/%FF").await.unwrap(),
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "id", "{b}");

    // Unknown routes, also inside the Swagger UI's own router.
    for path in ["/nowhere", "/swagger-ui/nope", "/jobs/x/results/a/b"] {
        let b = assert_problem(app.get(path).await, StatusCode::NOT_FOUND).await;
        assert!(b["detail"].as_str().unwrap().contains(path), "{b}");
    }

    // A method the resource does not take: named, and Allow still lists what it does take.
    for (method, path) in [
        (Method::PUT, "/jobs"),
        (Method::DELETE, "/calibrations/x"),
        (Method::POST, "/swagger-ui/"),
    ] {
        let r = send(method.clone(), path).await.unwrap();
        assert!(r.headers()["allow"].to_str().unwrap().contains("GET"));
        let b = assert_problem(r, StatusCode::METHOD_NOT_ALLOWED).await;
        let detail = b["detail"].as_str().unwrap();
        assert!(
            detail.contains(method.as_str()) && detail.contains(path),
            "{b}"
        );
    }

    // Query strings and JSON bodies the extractors refuse.
    for (path, named) in [("/jobs?limit=many", "limit"), ("/jobs?sort=asc", "sort")] {
        let b = assert_problem(app.get(path).await, StatusCode::BAD_REQUEST).await;
        assert!(b["detail"].as_str().unwrap().contains(named), "{b}");
    }
    let r = app
        .client
        .post(app.url("/processes/psf/execution"))
        .header("content-type", "text/plain")
        .body("{}")
        .send()
        .await
        .unwrap();
    let b = assert_problem(r, StatusCode::UNSUPPORTED_MEDIA_TYPE).await;
    assert!(
        b["detail"].as_str().unwrap().contains("Content-Type"),
        "{b}"
    );

    // A format the job list is not offered in: 400 naming `f`; `f=json` is the list (and
    // `f=html` the operator page, tests/api/page.rs).
    let b = assert_problem(app.get("/jobs?f=xml").await, StatusCode::BAD_REQUEST).await;
    assert!(b.to_string().contains("json"), "{b}");
    assert_eq!(app.get("/jobs?f=json").await.status(), StatusCode::OK);

    // The server goes on serving; its Swagger UI asks no outside validator.
    assert_eq!(app.get("/healthz").await.status(), StatusCode::OK);
    assert_eq!(app.get("/swagger-ui/").await.status(), StatusCode::OK);
    let init = app
        .get("/swagger-ui/swagger-initializer.js")
        .await
        .text()
        .await
        .unwrap();
    assert!(init.contains(r#""validatorUrl": "none""#), "{init}");
}
