# RAUL in a container: build stage (Rust), runtime on Debian bookworm with Debian's colmap 3.8
# (CPU) and ffmpeg. Build from the repository root:
#   docker build -f docker/Dockerfile -t raul .
#   docker run --rm -v "$PWD/phantoms:/data" raul config check /data/phantom-A/phantom.toml

FROM rust:1-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY configs ./configs
# Cargo.toml names a bench and an example: their files must be there for cargo to read it.
COPY benches ./benches
COPY examples ./examples
# With XFeat (the `xfeat` feature): the image is built once, so its build time does not matter.
RUN cargo build --release --locked --features xfeat --bin raul

FROM debian:bookworm-slim
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends colmap ffmpeg ca-certificates \
 && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/raul /usr/local/bin/raul
COPY configs /usr/share/raul/configs
ENV QT_QPA_PLATFORM=offscreen
WORKDIR /data
ENTRYPOINT ["raul"]
CMD ["doctor"]
