# lkalert service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t lkalert:0.1.0 .
# No `# syntax=` line: with one, BuildKit first pulls that frontend image, which fails where no
# registry is reachable; this file needs nothing beyond the builder's built-in syntax.
# docker/check.sh builds and runs this image on a container engine (see docker/README.md).

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

# --- build: the Rust toolchain image (gcc is there for the oniguruma C sources) -------------
FROM rust:${RUST_VERSION}-${DEBIAN_RELEASE} AS build
# libjpeg-turbo's static TurboJPEG library: JPEG frames decode exactly as PIL and OpenCV decode
# them. Linked statically (build.rs), so the runtime image needs no JPEG library.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libturbojpeg0-dev \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# .dockerignore keeps target/, .git and the Python tools out; the embedded default model pack
# is compiled in from tests/fixtures/vlm, so that folder stays in the context.
COPY . .
RUN cargo build --release --locked --bin lkalert

# --- runtime: slim Debian, non-root --------------------------------------------------------
FROM debian:${DEBIAN_RELEASE}-slim AS runtime
# A fixed uid/gid so volume permissions and Kubernetes' runAsUser can name it.
RUN groupadd --system --gid 10001 lkalert \
 && useradd --system --uid 10001 --gid lkalert --no-create-home --shell /usr/sbin/nologin lkalert \
 && mkdir -p /models \
 && chown lkalert:lkalert /models
COPY --from=build /src/target/release/lkalert /usr/local/bin/lkalert

# Container defaults; every other knob is an LKALERT_* variable too (docker/lkalert.env lists
# them all). Listen on every interface inside the container; log JSON lines for collectors.
ENV LKALERT_BIND=0.0.0.0:8080 \
    LKALERT_LOG_JSON=true \
    LKALERT_GRACE_PERIOD_S=30
# Model packs are mounted here; set LKALERT_MODEL_PACK=/models/<pack> to serve one. Unset,
# the binary serves its embedded (untrained) default pack.
VOLUME ["/models"]
WORKDIR /models
USER 10001:10001
EXPOSE 8080

# The service drains on SIGTERM and exits within LKALERT_GRACE_PERIOD_S: /readyz turns false
# first, then the listener closes, accepted work finishes, and what cannot is answered 503.
STOPSIGNAL SIGTERM
# The binary probes itself: the slim image has no curl. Model loading can take a while with a
# real pack (a 3B one in bf16: 10-54 s copied first from a local disk, the default; under a
# second served from its mapping; minutes from a slow volume), hence the start period.
HEALTHCHECK --interval=10s --timeout=3s --start-period=180s --retries=3 \
    CMD ["lkalert", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
ENTRYPOINT ["lkalert"]
CMD ["serve"]
