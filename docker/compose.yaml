# The svdeblur service with its data volume. From the repository root:
#   docker compose -f docker/compose.yaml build
#   docker compose -f docker/compose.yaml run --rm svdeblur token create --station ground-1
#   docker compose -f docker/compose.yaml up -d
# Settings come from the environment (or an .env file next to this one); see README "Configuration".
services:
  svdeblur:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        SVDEBLUR_GIT_COMMIT: ${SVDEBLUR_GIT_COMMIT:-unknown}
    image: svdeblur:latest
    command: ["serve"]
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
      RUST_LOG: ${RUST_LOG:-info}
    # Longer than the shutdown grace, so running jobs can finish before SIGKILL.
    stop_grace_period: 40s
    restart: unless-stopped

volumes:
  svdeblur-data:
