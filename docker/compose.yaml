# The svdeblur service with its data volume. From the repository root:
#   export SVDEBLUR_STATION_TOKEN=$(openssl rand -hex 32)   # the ground station's bearer token
#   docker compose -f docker/compose.yaml up -d --build
# Settings come from the environment (or a docker/.env file); see the README's "Docker" section.

x-image: &image
  image: svdeblur:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      SVDEBLUR_GIT_COMMIT: ${SVDEBLUR_GIT_COMMIT:-unknown}

services:
  # Stores the station token from the environment before the service starts (idempotent).
  tokens:
    <<: *image
    command: ["token", "add", "--station", "${SVDEBLUR_STATION:-ground-1}"]
    environment:
      SVDEBLUR_STATION_TOKEN: ${SVDEBLUR_STATION_TOKEN:?set SVDEBLUR_STATION_TOKEN, e.g. to the output of openssl rand -hex 32}
    volumes:
      - svdeblur-data:/data
    restart: "no"

  svdeblur:
    <<: *image
    command: ["serve"]
    depends_on:
      tokens:
        condition: service_completed_successfully
    ports:
      - "${SVDEBLUR_PORT:-8080}:8080"
    volumes:
      - svdeblur-data:/data
    environment:
      SVDEBLUR_WORKERS: ${SVDEBLUR_WORKERS:-1}
      SVDEBLUR_COMPUTE_THREADS: ${SVDEBLUR_COMPUTE_THREADS:-0}
      SVDEBLUR_RETENTION_SECONDS: ${SVDEBLUR_RETENTION_SECONDS:-0}
      SVDEBLUR_MAX_BODY_BYTES: ${SVDEBLUR_MAX_BODY_BYTES:-536870912}
      SVDEBLUR_SHUTDOWN_GRACE_SECONDS: ${SVDEBLUR_SHUTDOWN_GRACE_SECONDS:-30}
      SVDEBLUR_IDEMPOTENCY_SECONDS: ${SVDEBLUR_IDEMPOTENCY_SECONDS:-86400}
      RUST_LOG: ${RUST_LOG:-info}
    # Longer than the shutdown grace, so running jobs can finish before SIGKILL.
    stop_grace_period: 40s
    restart: unless-stopped

volumes:
  svdeblur-data:
