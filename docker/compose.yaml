# The svdeblur service with its data volume. From the repository root:
#   export SVDEBLUR_STATION_TOKEN=$(openssl rand -hex 32)   # the ground station's bearer token
#   docker compose -f docker/compose.yaml up -d --build
# Settings come from the environment (or a docker/.env file); see the README's "Docker" section.
#
# On PostgreSQL instead of the SQLite file (the `postgres` profile: a PostgreSQL server, the
# token step and two service nodes sharing it and one blob volume):
#   export SVDEBLUR_STATION_TOKEN=$(openssl rand -hex 32) POSTGRES_PASSWORD=$(openssl rand -hex 16)
#   docker compose -f docker/compose.yaml --profile postgres up -d --build \
#     postgres tokens-pg svdeblur-pg-1 svdeblur-pg-2
#
# Separate API and worker nodes sharing a PostgreSQL database and an S3 bucket (the `scale-out`
# profile: PostgreSQL, MinIO, a step creating the bucket, the token step, two `--role api` nodes
# and two `--role worker` nodes, each node with a data volume of its own for staging and its
# read cache):
#   export SVDEBLUR_STATION_TOKEN=$(openssl rand -hex 32) POSTGRES_PASSWORD=$(openssl rand -hex 16) \
#     MINIO_ROOT_PASSWORD=$(openssl rand -hex 16)
#   docker compose -f docker/compose.yaml --profile scale-out up -d --build \
#     postgres minio bucket tokens-scale api-1 api-2 worker-1 worker-2

x-image: &image
  image: svdeblur:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      SVDEBLUR_GIT_COMMIT: ${SVDEBLUR_GIT_COMMIT:-unknown}

# The database of the `postgres` profile's nodes.
x-database-url: &database-url postgres://svdeblur:${POSTGRES_PASSWORD:-}@postgres:5432/svdeblur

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

  # ---- the `postgres` profile ----

  postgres:
    image: postgres:16-bookworm
    profiles: ["postgres", "scale-out"]
    environment:
      POSTGRES_USER: svdeblur
      POSTGRES_DB: svdeblur
      # Required by the image (it refuses to start without one).
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-}
    volumes:
      - svdeblur-postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U svdeblur -d svdeblur"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  tokens-pg:
    <<: *image
    profiles: ["postgres"]
    command: ["token", "add", "--station", "${SVDEBLUR_STATION:-ground-1}"]
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      SVDEBLUR_DATABASE_URL: *database-url
      SVDEBLUR_STATION_TOKEN: ${SVDEBLUR_STATION_TOKEN:?set SVDEBLUR_STATION_TOKEN, e.g. to the output of openssl rand -hex 32}
    restart: "no"

  svdeblur-pg-1: &pg-node
    <<: *image
    profiles: ["postgres"]
    command: ["serve"]
    depends_on:
      tokens-pg:
        condition: service_completed_successfully
    ports:
      - "${SVDEBLUR_PORT:-8080}:8080"
    # Nodes on one database share the blob folder (a shared mount): each reads what another wrote.
    volumes:
      - svdeblur-blobs:/data
    environment:
      SVDEBLUR_DATABASE_URL: *database-url
      SVDEBLUR_WORKERS: ${SVDEBLUR_WORKERS:-1}
      SVDEBLUR_COMPUTE_THREADS: ${SVDEBLUR_COMPUTE_THREADS:-0}
      SVDEBLUR_RETENTION_SECONDS: ${SVDEBLUR_RETENTION_SECONDS:-0}
      SVDEBLUR_MAX_BODY_BYTES: ${SVDEBLUR_MAX_BODY_BYTES:-536870912}
      SVDEBLUR_SHUTDOWN_GRACE_SECONDS: ${SVDEBLUR_SHUTDOWN_GRACE_SECONDS:-30}
      SVDEBLUR_IDEMPOTENCY_SECONDS: ${SVDEBLUR_IDEMPOTENCY_SECONDS:-86400}
      RUST_LOG: ${RUST_LOG:-info}
    stop_grace_period: 40s
    restart: unless-stopped

  svdeblur-pg-2:
    <<: *pg-node
    ports:
      - "${SVDEBLUR_PORT_2:-8081}:8080"

  # ---- the `scale-out` profile (with the `postgres` service above) ----

  minio:
    image: minio/minio:latest
    profiles: ["scale-out"]
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-svdeblur}
      # Required (at least 8 characters; MinIO refuses to start without); empty by default so
      # that the other profiles need no MinIO setting.
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-}
    volumes:
      - svdeblur-minio:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  # Creates the nodes' bucket (idempotent: it runs at every start).
  bucket:
    image: minio/mc:latest
    profiles: ["scale-out"]
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-svdeblur}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - mc alias set store http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" && mc mb --ignore-existing store/svdeblur
    restart: "no"

  tokens-scale:
    <<: *image
    profiles: ["scale-out"]
    command: ["token", "add", "--station", "${SVDEBLUR_STATION:-ground-1}"]
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      SVDEBLUR_DATABASE_URL: *database-url
      SVDEBLUR_STATION_TOKEN: ${SVDEBLUR_STATION_TOKEN:?set SVDEBLUR_STATION_TOKEN, e.g. to the output of openssl rand -hex 32}
    restart: "no"

  api-1: &scale-node
    <<: *image
    profiles: ["scale-out"]
    command: ["serve", "--role", "api"]
    depends_on:
      tokens-scale:
        condition: service_completed_successfully
      bucket:
        condition: service_completed_successfully
    ports:
      - "${SVDEBLUR_PORT:-8080}:8080"
    # The node's own staging folder and read cache: the blobs are in the bucket.
    volumes:
      - svdeblur-api-1:/data
    environment: &scale-environment
      SVDEBLUR_DATABASE_URL: *database-url
      SVDEBLUR_BLOBS: s3://svdeblur/blobs
      AWS_ENDPOINT_URL: http://minio:9000
      AWS_ALLOW_HTTP: "true"
      AWS_REGION: us-east-1
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-svdeblur}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-}
      SVDEBLUR_WORKERS: ${SVDEBLUR_WORKERS:-1}
      SVDEBLUR_COMPUTE_THREADS: ${SVDEBLUR_COMPUTE_THREADS:-0}
      SVDEBLUR_RETENTION_SECONDS: ${SVDEBLUR_RETENTION_SECONDS:-0}
      SVDEBLUR_MAX_BODY_BYTES: ${SVDEBLUR_MAX_BODY_BYTES:-536870912}
      SVDEBLUR_SHUTDOWN_GRACE_SECONDS: ${SVDEBLUR_SHUTDOWN_GRACE_SECONDS:-30}
      SVDEBLUR_IDEMPOTENCY_SECONDS: ${SVDEBLUR_IDEMPOTENCY_SECONDS:-86400}
      RUST_LOG: ${RUST_LOG:-info}
    stop_grace_period: 40s
    restart: unless-stopped

  api-2:
    <<: *scale-node
    ports:
      - "${SVDEBLUR_PORT_2:-8081}:8080"
    volumes:
      - svdeblur-api-2:/data

  # Workers answer only /healthz, /readyz and /metrics: no published port.
  worker-1:
    <<: *scale-node
    command: ["serve", "--role", "worker"]
    ports: []
    volumes:
      - svdeblur-worker-1:/data

  worker-2:
    <<: *scale-node
    command: ["serve", "--role", "worker"]
    ports: []
    volumes:
      - svdeblur-worker-2:/data

volumes:
  svdeblur-data:
  svdeblur-postgres:
  svdeblur-blobs:
  svdeblur-minio:
  svdeblur-api-1:
  svdeblur-api-2:
  svdeblur-worker-1:
  svdeblur-worker-2:
