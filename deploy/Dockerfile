# levee: the server and the workers in one image (DESIGN §3.5).
#   docker build -f deploy/Dockerfile -t levee .
# Stage 1 builds the release binary; stage 2 is a slim runtime with the binary alone.
FROM rust:1-bookworm AS build
WORKDIR /src
# the context is the repository (see .dockerignore: no target/, no data)
COPY . .
RUN cargo build --release --locked --features s3 --bin levee \
    && strip target/release/levee

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/levee levee \
    && mkdir -p /var/lib/levee \
    && chown levee /var/lib/levee
COPY --from=build /src/target/release/levee /usr/local/bin/levee
USER levee
WORKDIR /var/lib/levee
VOLUME /var/lib/levee
EXPOSE 8080
# SIGTERM: running jobs checkpoint and go back to the queue (allow about 10 s)
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/levee"]
CMD ["serve", "--bind", "0.0.0.0:8080", "--data-dir", "/var/lib/levee"]
