# syntax=docker/dockerfile:1
# driftcast: build with the Rust toolchain, run from a slim Debian as a non-root user.
#   docker build -t driftcast .
#   docker run -p 8080:8080 -v driftcast-data:/data driftcast
# The base images are build arguments so that a machine without a registry can supply local
# ones (scripts/container-test.sh does); the defaults are the public images.
ARG RUST_IMAGE=rust:1.95-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS build
# Cargo features of the build. Empty by default: the page's samples are then all permissively
# licensed. `--build-arg FEATURES=kitti-sample` adds the KITTI sample drive, which is
# CC BY-NC-SA 3.0 (non-commercial use only; see docs/deploy.md).
ARG FEATURES=""
WORKDIR /src
COPY . .
# The registry and target caches speed up rebuilds; the binary is copied out of the cached
# target folder within the same step. The web page (static/) is compiled into the binary.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin driftcast --features "${FEATURES}" \
    && install -D -m 0755 target/release/driftcast /out/driftcast

FROM ${RUNTIME_IMAGE}
# The service user (no login, no home) owns the data volume.
RUN mkdir -p /data && chown 10001:10001 /data
WORKDIR /app
COPY --from=build /out/driftcast /app/driftcast
ENV DRIFTCAST_ADDR=0.0.0.0:8080 \
    DRIFTCAST_DATA_DIR=/data \
    DRIFTCAST_LOG_FORMAT=json \
    PATH=/app:$PATH
VOLUME ["/data"]
EXPOSE 8080
USER 10001:10001
# The image has no curl: the binary probes itself (GET /healthz on DRIFTCAST_ADDR).
HEALTHCHECK --interval=10s --timeout=5s --start-period=5s --retries=3 CMD ["/app/driftcast", "healthcheck"]
# SIGTERM starts the graceful drain (readiness 503, in-flight requests finish, jobs
# checkpoint) which ends within DRIFTCAST_SHUTDOWN_DEADLINE_S (default 20 s): give the
# orchestrator's stop timeout a little more than that.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/app/driftcast"]
CMD ["serve"]
