# pvfleet service image (see docker-compose.yml and deploy/README.md).
# Base images pinned to exact versions: the Rust toolchain this repository is built and
# tested with, and a Debian 12 point release.
FROM rust:1.95.0-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin pvfleet

FROM debian:12.12-slim
# CA roots for a public mqtts:// broker or HTTPS peers; nothing else is installed.
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* && useradd --system --uid 10001 pvfleet
COPY --from=build /src/target/release/pvfleet /usr/local/bin/pvfleet
USER pvfleet
EXPOSE 8443
ENTRYPOINT ["pvfleet"]
CMD ["serve"]
