# syntax=docker/dockerfile:1
# One image for the whole farm: `coordinator`, `worker` and `render`.
# Build from the repository root:
#   docker build -f deploy/Dockerfile -t render-farm:0.1.0 .

# --- build stage: the Rust toolchain, the sources, a release build ---------
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# protoc is vendored (protoc-bin-vendored): no system packages needed.
COPY . .
RUN cargo build --release --locked --bin coordinator --bin worker --bin render \
 && mkdir /out \
 && cp target/release/coordinator target/release/worker target/release/render /out/

# --- runtime stage: the binaries on a slim Debian, nothing else ------------
FROM debian:bookworm-slim AS runtime
# A fixed numeric uid so Kubernetes' runAsNonRoot can verify it, and a home
# that owns the store's directory (mount a volume there).
RUN groupadd --system --gid 10001 farm \
 && useradd --system --uid 10001 --gid farm --home-dir /var/lib/farm --create-home farm
COPY --from=build /out/ /usr/local/bin/
USER 10001:10001
WORKDIR /var/lib/farm
# Inside a container the coordinator must listen beyond loopback; the store
# lives on the volume.
ENV FARM_HTTP=0.0.0.0:8080 \
    FARM_GRPC=0.0.0.0:50051 \
    FARM_DATA_DIR=/var/lib/farm \
    FARM_LOG_FORMAT=json
EXPOSE 8080 50051
VOLUME ["/var/lib/farm"]
CMD ["coordinator"]
