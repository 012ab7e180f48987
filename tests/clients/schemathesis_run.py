"""Schemathesis against a running svdeblur server's OpenAPI 3.1 document, every phase.

Run by tests/api/clients.rs on a server it started with a station token and a metrics token,
after storing a calibration, a capture and a finished job whose ids it passes here, so that
generated requests reach real resources: the stateful phase follows the document's links from
each new job to its status, results, provenance, events and dismissal; the path ids are drawn
from the stored ones as well as generated, and execute bodies of the stored-capture form name
the stored capture (schemathesis_hooks.py).

Checks: all of schemathesis's, with one stated rule: a schema-valid request may be refused with
422 (the body is well formed, its meaning is not: an unknown capture, a calibration whose
PSDs cannot be fitted), as RFC 9110 defines 422; a 400 for a schema-valid request counts as a
failure (the description would promise what the server refuses). And one check is off:
`use_after_free`, which expects a 404 from a resource after its DELETE. A dismissed job stays
readable with status `dismissed` (an OGC status code, which the job list's `status=dismissed`
filter finds), by design; a deleted capture does answer 404, which
`tests/api/jobs.rs` asserts.

Exit 0 only when schemathesis found no failure, generated at least --min-cases cases, and ran
the stateful phase. Usage:

    python3 schemathesis_run.py URL --token T --metrics-token M --capture ID \
        --calibration ID --job ID --out DIR [--max-examples N] [--min-cases N]
"""

import argparse
import json
import os
import pathlib
import re
import subprocess
import sys


def main() -> int:
    a = argparse.ArgumentParser()
    a.add_argument("url")
    a.add_argument("--token", required=True)
    a.add_argument("--metrics-token", required=True)
    a.add_argument("--capture", required=True)
    a.add_argument("--calibration", required=True)
    a.add_argument("--job", required=True)
    a.add_argument("--out", required=True)
    a.add_argument("--max-examples", type=int, default=60)
    a.add_argument("--min-cases", type=int, default=2000)
    a.add_argument("--seed", type=int, default=20261218)
    args = a.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def values(*ids: str) -> str:
        return json.dumps(list(ids))

    config = f"""
seed = {args.seed}
workers = 2
request-timeout = 30.0
# A job's event stream lasts until the job is final: read its first events, then close.
max-stream-events = 2

[auth.openapi.bearer]
bearer = {json.dumps(args.token)}

[auth.openapi.metrics]
bearer = {json.dumps(args.metrics_token)}

[generation]
max-examples = {args.max_examples}

[phases.stateful]
max-steps = 20

[checks.positive_data_acceptance]
expected-statuses = ["2xx", "401", "403", "404", "409", "410", "422", "429"]

[checks.negative_data_rejection]
expected-statuses = [400, 401, 403, 404, 405, 406, 409, 410, 413, 415, 422, 428, 429]

[dictionaries.jobs]
values = {values(args.job)}

[dictionaries.captures]
values = {values(args.capture)}

[dictionaries.calibrations]
values = {values(args.calibration)}

[dictionaries.results]
values = ["psf_grid.npy", "psf_grid.json", "psf_overlay.png", "report.json", "restored.tiff"]

# `f=html` is the operator page, served without a token (the page holds no data and signs in
# itself): the job routes are tested in their JSON form, where the token is required.
[[operations]]
include-path-regex = "^/jobs$"
parameters = {{ "query.f" = "json" }}

[[operations]]
include-path-regex = "^/jobs/\\\\{{id\\\\}}"
parameters = {{ "path.id" = {{ dictionary = "jobs", probability = 0.7 }}, "path.name" = {{ dictionary = "results", probability = 0.7 }}, "query.f" = "json" }}

[[operations]]
include-path-regex = "^/captures/\\\\{{id\\\\}}"
parameters = {{ "path.id" = {{ dictionary = "captures", probability = 0.5 }} }}

[[operations]]
include-path-regex = "^/calibrations/\\\\{{id\\\\}}"
parameters = {{ "path.id" = {{ dictionary = "calibrations", probability = 0.7 }} }}

"""
    config_path = out / "schemathesis.toml"
    config_path.write_text(config)
    command = [
        sys.executable, "-m", "schemathesis.cli", "--config-file", str(config_path), "run",
        f"{args.url}/openapi.json", "--checks", "all", "--exclude-checks", "use_after_free",
        "--report", "junit", "--report-dir", str(out),
    ]
    print("$", " ".join(command), flush=True)
    # schemathesis_hooks.py points execute bodies at the stored capture.
    env = dict(os.environ)
    here = str(pathlib.Path(__file__).resolve().parent)
    env["PYTHONPATH"] = here + os.pathsep + env.get("PYTHONPATH", "")
    env["SCHEMATHESIS_HOOKS"] = "schemathesis_hooks"
    env["SVDEBLUR_STORED_CAPTURE"] = args.capture
    # Run in the output folder: schemathesis keeps its cache of found failures where it runs.
    run = subprocess.run(command, capture_output=True, text=True, env=env, cwd=out)
    text = run.stdout + run.stderr
    (out / "schemathesis.txt").write_text(text)
    print(text)
    generated = re.search(r"(\d+) generated", text)
    cases = int(generated.group(1)) if generated else 0
    stateful = re.search(r"(\S+)\s+Stateful", text)
    problems = []
    if run.returncode != 0:
        problems.append(f"schemathesis exited with {run.returncode}")
    if cases < args.min_cases:
        problems.append(f"only {cases} cases generated (at least {args.min_cases} wanted)")
    if not stateful or stateful.group(1) != "✅":
        problems.append("the stateful phase did not run to a pass")
    for p in problems:
        print("FAIL:", p, file=sys.stderr)
    print(f"schemathesis: {cases} cases, stateful {stateful.group(1) if stateful else 'absent'}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
