# svdeblur service image. Build from the repository root:
#   docker build -f docker/Dockerfile --build-arg SVDEBLUR_GIT_COMMIT="$(git rev-parse HEAD)" -t svdeblur .
# The same steps run without Docker in .ci/run (release build, then docker/smoke-test.sh).

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# Recorded in every result's provenance (the build context has no git history).
ARG SVDEBLUR_GIT_COMMIT=unknown
ENV SVDEBLUR_GIT_COMMIT=${SVDEBLUR_GIT_COMMIT}
COPY Cargo.toml Cargo.lock build.rs ./
COPY src ./src
COPY migrations ./migrations
COPY benches ./benches
# The OpenAPI 3.0 definition, served as committed; the demo's scene; both built into the binary.
COPY openapi/openapi-3.0.json ./openapi/
COPY examples/scenes/natural_image.toml ./examples/scenes/
COPY examples/images/astronaut_gray.png ./examples/images/
RUN cargo build --release --locked --bin svdeblur \
    && install -m 0755 target/release/svdeblur /usr/local/bin/svdeblur

FROM debian:bookworm-slim
# An unprivileged user owning the data volume (SQLite file and blob store).
RUN useradd --system --uid 10001 --user-group --no-create-home --home-dir /data svdeblur \
    && mkdir /data \
    && chown svdeblur:svdeblur /data
COPY --from=build /usr/local/bin/svdeblur /usr/local/bin/svdeblur
USER 10001:10001
WORKDIR /data
VOLUME /data
ENV SVDEBLUR_BIND=0.0.0.0:8080 \
    SVDEBLUR_DATA_DIR=/data
EXPOSE 8080
# The binary checks itself: no curl in the image, no network beyond the loopback.
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
    CMD ["svdeblur", "client", "health", "--server", "http://127.0.0.1:8080", "--attempts", "1"]
ENTRYPOINT ["svdeblur"]
CMD ["serve"]
