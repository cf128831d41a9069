# sea-serve container image: `docker build -t sea-serve .`
# The build stage runs scripts/build-dist.sh, the same script `make test` runs outside
# Docker, so the image's build steps are tested on every CI run.
# GPU variant (docs/deploy.md): `--build-arg ORT=gpu` adds ONNX Runtime's CUDA 13 build
# (with its CUDA and TensorRT providers) in /app/lib-gpu, and RUNTIME_IMAGE must then be an
# image with the CUDA 13 runtime, cuBLAS, cuFFT and cuDNN 9 (e.g. NVIDIA's CUDA 13 cuDNN
# runtime image); run it with SEA_DEVICE=cuda SEA_ORT_LIB=/app/lib-gpu/libonnxruntime.so.1.31.1.
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM rust:1.95.0-slim-bookworm AS build
ARG ORT=cpu
# python3-pip: scripts/setup-ort.sh fetches ONNX Runtime's library from its PyPI wheel
# (checksummed), as the project's own setup does; cmake + nasm build libjpeg-turbo
# (scripts/setup-build.sh).
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-pip ca-certificates cmake nasm \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN PROFILE=release DIST=/dist ./scripts/build-dist.sh \
 && if [ "$ORT" = gpu ]; then \
      ./scripts/setup-ort.sh --gpu && mkdir -p /dist/lib-gpu && cp -a .ort-gpu/. /dist/lib-gpu/; \
    fi

# hadolint ignore=DL3006
FROM ${RUNTIME_IMAGE}
# curl: the HEALTHCHECK. Nothing else is added to the base image.
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin sea
COPY --from=build --chown=root:root /dist /app
WORKDIR /app
USER 10001
# Every setting of `sea-serve serve` is a SEA_* variable (README, Configuration).
ENV SEA_MODEL=/app/models/sea-tiny \
    SEA_HTTP_ADDR=0.0.0.0:8080 \
    SEA_GRPC_ADDR=0.0.0.0:50051 \
    SEA_LOG_FORMAT=json \
    SEA_ORT_LIB=/app/lib/libonnxruntime.so.1.31.1
EXPOSE 8080 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD ["curl", "-fsS", "http://127.0.0.1:8080/readyz"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["/app/sea-serve"]
CMD ["serve"]
