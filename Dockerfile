# pvfleet service image (see docker-compose.yml).
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin pvfleet

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 pvfleet
COPY --from=build /src/target/release/pvfleet /usr/local/bin/pvfleet
USER pvfleet
EXPOSE 8443
ENTRYPOINT ["pvfleet"]
CMD ["serve"]
