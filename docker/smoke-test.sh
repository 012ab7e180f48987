#!/usr/bin/env bash
# The Docker image's run-time steps without a Docker engine, on a release binary: the image's
# environment (SVDEBLUR_BIND=0.0.0.0, an empty data dir), the refusal to serve open on a
# non-loopback address, `token add` from the environment (what docker/compose.yaml runs, twice:
# it runs at every start), `token create`, `serve`, and the HEALTHCHECK command.
# Usage: docker/smoke-test.sh target/release/svdeblur
set -euo pipefail
bin=${1:?usage: docker/smoke-test.sh path/to/svdeblur}
work=$(mktemp -d)
pid=""
cleanup() {
    if [ -n "$pid" ]; then kill "$pid" 2>/dev/null || true; fi
    rm -rf "$work"
}
trap cleanup EXIT
export SVDEBLUR_DATA_DIR="$work/data" SVDEBLUR_BIND=0.0.0.0:0

if timeout 20 "$bin" serve >/dev/null 2>"$work/refused.log"; then
    echo "smoke test: serve started without a token on 0.0.0.0" >&2
    exit 1
fi
grep -q "token create" "$work/refused.log"

token=0123456789abcdef0123456789abcdef
SVDEBLUR_STATION_TOKEN="$token" "$bin" token add --station smoke
SVDEBLUR_STATION_TOKEN="$token" "$bin" token add --station smoke
"$bin" token create --station other >/dev/null
"$bin" serve >"$work/stdout" 2>"$work/server.log" &
pid=$!
for _ in $(seq 200); do
    grep -q '^listening on ' "$work/stdout" && break
    sleep 0.1
done
port=$(sed -n 's|^listening on http://0\.0\.0\.0:\([0-9]*\)$|\1|p' "$work/stdout")
if [ -z "$port" ]; then
    echo "smoke test: the server did not start" >&2
    cat "$work/server.log" >&2
    exit 1
fi
"$bin" client health --server "http://127.0.0.1:$port" --attempts 1
# The token authenticates: an unknown job is a 404, not a 401.
if SVDEBLUR_TOKEN="$token" "$bin" client status none --server "http://127.0.0.1:$port" 2>"$work/status.log"; then
    echo "smoke test: an unknown job was found" >&2
    exit 1
fi
grep -q "404" "$work/status.log"
kill -TERM "$pid"
wait "$pid"
pid=""
echo "smoke test passed: release binary on an empty data dir, token, serve, health check"
