# glycemic-cds: multi-stage build of the release binary, run as a non-root user with the SQLite
# audit log on a volume.
#
#   docker build -t glycemic-cds .
#   docker run -p 8080:8080 -v gcds-data:/data glycemic-cds
#
# The first start prints one API key per role to standard output (docker logs), once, and
# writes them to /data/first-start-keys.txt (mode 0600, on the volume): delete it once stored.

FROM rust:1.95-bookworm AS build
WORKDIR /src
# Dependencies first, so that a source change does not rebuild them.
COPY Cargo.toml Cargo.lock ./
RUN mkdir -p src benches && echo 'fn main() {}' > src/main.rs && echo '' > src/lib.rs \
    && echo 'fn main() {}' > benches/engine.rs \
    && cargo build --release --locked --bin glycemic-cds \
    && rm -rf src benches target/release/glycemic-cds target/release/deps/glycemic_cds-* target/release/.fingerprint/glycemic-cds-*
COPY src src
COPY migrations migrations
COPY protocols protocols
COPY priors priors
COPY benches benches
COPY openapi.yaml ./
RUN cargo build --release --locked --bin glycemic-cds

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin gcds \
    && mkdir -p /data && chown gcds:gcds /data
COPY --from=build /src/target/release/glycemic-cds /usr/local/bin/glycemic-cds
USER 10001:10001
VOLUME ["/data"]
ENV GLYCEMIC_CDS_BIND=0.0.0.0:8080 \
    GLYCEMIC_CDS_DATABASE=sqlite:///data/glycemic-cds.db \
    GLYCEMIC_CDS_KEYS_FILE=/data/first-start-keys.txt \
    GLYCEMIC_CDS_LOG=info
EXPOSE 8080
# The image has no curl: the binary asks its own /healthz.
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
    CMD ["glycemic-cds", "healthcheck"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["glycemic-cds"]
CMD ["serve"]
