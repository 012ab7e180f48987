"""An OGC API - Processes round trip driven by OWSLib, as a generic OGC client makes it.

Run by tests/api/clients.rs against a server it started with a station token and with
fetches from loopback allowed. This script serves the capture's files itself, over HTTP on a
loopback port, and gives the server only their URLs: landing page, `api()` (the OpenAPI 3.0
document OWSLib looks for under `service-desc`), conformance, the process list and one
description, then an asynchronous execute of `restore-tv` whose image and PSD stream are
given by reference (`href`) and whose calibration is given inline (`value`), the job's status
followed by the links the server returned, and the results.

Exit 0 only when every step gave what OGC API - Processes Part 1 says; each failed check is
printed. Usage:

    python3 owslib_round_trip.py URL --token T --files DIR
    (DIR holds calibration.json, blurred.png and stream.csv)
"""

import argparse
import functools
import http.server
import json
import pathlib
import sys
import threading
import time

import requests
from owslib.ogcapi.processes import Processes

CORE = "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core"


def serve_files(folder: pathlib.Path) -> str:
    """A file server for `folder` on a free loopback port, in a thread; its base URL."""
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return f"http://127.0.0.1:{server.server_address[1]}"


def main() -> int:
    a = argparse.ArgumentParser()
    a.add_argument("url")
    a.add_argument("--token", required=True)
    a.add_argument("--files", required=True)
    args = a.parse_args()
    files = pathlib.Path(args.files)
    failures = []

    def check(ok: bool, what: str) -> None:
        print(("ok  " if ok else "FAIL") + " " + what, flush=True)
        if not ok:
            failures.append(what)

    auth = {"Authorization": f"Bearer {args.token}"}
    p = Processes(args.url, headers=dict(auth))
    check(any(l.get("rel") == "service-desc" for l in p.links), "landing page links service-desc")
    api = p.api()
    check(api.get("openapi", "").startswith("3.0"), f"api() gives OpenAPI 3.0 ({api.get('openapi')})")
    check("paths" in api and any(k.endswith("/execution") for k in api["paths"]), "api() has execution paths")
    conformance = p.conformance()
    check(CORE in conformance.get("conformsTo", []), "conformance lists the Processes core class")
    processes = p.processes()
    ids = [x["id"] for x in processes]
    check("restore-tv" in ids and "psf" in ids, f"processes listed: {ids}")
    description = p.process("restore-tv")
    inputs = description.get("inputs", {})
    for name in ("image", "psd", "calibration"):
        check(name in inputs, f"restore-tv describes the input {name}")

    base = serve_files(files)
    calibration = json.loads((files / "calibration.json").read_text())
    status = p.execute(
        "restore-tv",
        inputs={
            "image": {"href": f"{base}/blurred.png", "type": "image/png"},
            "psd": {"href": f"{base}/stream.csv", "type": "text/csv"},
            "calibration": {"value": calibration, "mediaType": "application/json"},
        },
        async_=True,
    )
    check(status.get("status") == "accepted", f"execute answers statusInfo accepted ({status.get('status')})")
    job_id = status.get("jobID")
    location = p.response_headers.get("Location", "")
    check(location.startswith("http") and location.endswith(f"/jobs/{job_id}"), f"Location is absolute: {location}")
    self_link = next((l["href"] for l in status.get("links", []) if l.get("rel") == "self"), location)
    deadline = time.time() + 180
    while status.get("status") in ("accepted", "running") and time.time() < deadline:
        time.sleep(0.5)
        status = requests.get(self_link, headers=auth, timeout=30).json()
    check(status.get("status") == "successful", f"the job succeeds ({status.get('status')}: {status.get('message')})")
    results_href = next(
        (l["href"] for l in status.get("links", []) if l.get("rel", "").endswith("/results")), None
    )
    check(results_href is not None and results_href.startswith("http"), f"statusInfo links its results: {results_href}")
    if results_href:
        results = requests.get(results_href, headers=auth, timeout=30).json()
        restored = results.get("restored.tiff", {})
        check(restored.get("type") == "image/tiff", "results give restored.tiff by reference")
        body = requests.get(restored.get("href", ""), headers=auth, timeout=60).content
        check(body[:4] in (b"II*\x00", b"MM\x00*"), f"restored.tiff is a TIFF ({len(body)} bytes)")
    print(f"owslib round trip: {len(failures)} failed check(s)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
