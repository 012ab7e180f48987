# svdeblur service image. Build from the repository root:
#   docker build -f docker/Dockerfile --build-arg SVDEBLUR_GIT_COMMIT="$(git rev-parse HEAD)" -t svdeblur .
# The same steps run without Docker in .ci/run (release build, then docker/smoke-test.sh).

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# The dependencies first, in a layer of their own: built against stub sources from the manifest
# and the lock file alone, so a change to the sources rebuilds only the crate. (The stubs' own
# outputs are removed, and the real sources touched, so that cargo cannot take the stub's
# build for theirs.)
COPY Cargo.toml Cargo.lock build.rs ./
RUN mkdir -p src benches \
    && echo 'fn main() {}' > src/main.rs \
    && touch src/lib.rs \
    && for b in operator restore psf simulate service; do echo 'fn main() {}' > "benches/$b.rs"; done \
    && SVDEBLUR_GIT_COMMIT=dependencies cargo build --release --locked --bin svdeblur \
    && rm -rf src benches target/release/svdeblur* target/release/deps/svdeblur* \
        target/release/.fingerprint/svdeblur-* target/release/build/svdeblur-*
# Recorded in every result's provenance (the build context has no git history).
ARG SVDEBLUR_GIT_COMMIT=unknown
ENV SVDEBLUR_GIT_COMMIT=${SVDEBLUR_GIT_COMMIT}
COPY src ./src
COPY migrations ./migrations
COPY benches ./benches
# The OpenAPI 3.0 definition, served as committed; the example scenes and images the binary
# carries (the demo's and the accuracy benchmark's).
COPY openapi/openapi-3.0.json ./openapi/
COPY examples/scenes ./examples/scenes
COPY examples/images ./examples/images
RUN find src benches -name '*.rs' -exec touch {} + \
    && cargo build --release --locked --bin svdeblur \
    && install -m 0755 target/release/svdeblur /usr/local/bin/svdeblur

FROM debian:bookworm-slim
ARG SVDEBLUR_GIT_COMMIT=unknown
ARG SVDEBLUR_VERSION=0.1.0
# OCI image annotations (https://github.com/opencontainers/image-spec/blob/main/annotations.md).
LABEL org.opencontainers.image.title="svdeblur" \
      org.opencontainers.image.description="Restoration of images blurred by spatially-variant platform motion, from PSD sensor streams (OGC API - Processes service)" \
      org.opencontainers.image.version="${SVDEBLUR_VERSION}" \
      org.opencontainers.image.revision="${SVDEBLUR_GIT_COMMIT}" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"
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
