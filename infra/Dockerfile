# syntax=docker/dockerfile:1
#
# eds-cloud, the EdgeSentry ingest service: multi-stage build, small Debian runtime image.
#
# NOT RUN HERE: the machine this was written on has the docker CLI but no Docker engine, so this
# file has never been built. It was checked by reading only.
#
# Build from the repository root (the whole workspace is needed: cargo loads every member):
#   docker build -f infra/Dockerfile -t edgesentry/eds-cloud .
# infra/Dockerfile.dockerignore keeps target/, .git/ and fuzz artefacts out of the context.
# Run: docker run -v $PWD/eds-cloud.toml:/etc/eds-cloud/eds-cloud.toml edgesentry/eds-cloud
#
# The AWS SDK crates need rustc >= 1.94.1 (the workspace is built with 1.95); the release build
# takes several minutes cold.

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

FROM rust:${RUST_VERSION}-${DEBIAN_RELEASE} AS build
WORKDIR /src
COPY . .
# Cache mounts keep the registry and build artefacts between builds (BuildKit); the binary is
# copied out of the cached target directory because a cache mount is not part of the layer.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p eds-cloud --bin eds-cloud \
    && install -D -m 0755 target/release/eds-cloud /out/eds-cloud

FROM debian:${DEBIAN_RELEASE}-slim AS runtime
# ca-certificates: TLS to AWS endpoints. tini: PID 1 that forwards SIGTERM (clean shutdown).
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates tini \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/eds-cloud --create-home eds
COPY --from=build /out/eds-cloud /usr/local/bin/eds-cloud
USER eds
WORKDIR /var/lib/eds-cloud
EXPOSE 8080
ENV RUST_LOG=info
ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/eds-cloud"]
CMD ["serve", "--config", "/etc/eds-cloud/eds-cloud.toml"]
