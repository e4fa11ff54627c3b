# syntax=docker/dockerfile:1
# ParticlePose gRPC server on an NVIDIA GPU (falls back to the CPU where none is visible).
#
#   docker build -t particlepose:0.1.0 .
#   docker run --rm --gpus all -p 50051:50051 -p 9464:9464 particlepose:0.1.0
#
# Settings: append `particlepose serve` flags after the image name (the last one given wins), set
# PARTICLEPOSE_<SETTING> variables (`-e PARTICLEPOSE_LATENT_CACHE=true`), or mount a JSON/TOML file
# and pass `--config FILE`; flags beat variables, variables beat the file. Objects and checkpoint: mount over
# /opt/particlepose/assets/objects and /opt/particlepose/assets/model (see README "Deploy on a GPU").
# Objects of your own: an image built on this one can build their latent tables at build time, so
# that no start encodes them (about 40 s an object on 2 CPU cores; the tables go to the cache
# folder the server reads by default):
#   FROM particlepose:0.1.0
#   COPY my_models /home/particlepose/my_models
#   RUN particlepose build-tables --model generalist --objects /home/particlepose/my_models
#   CMD ["--model", "generalist", "--objects", "/home/particlepose/my_models"]
#
# The CUDA "base" flavour, not "runtime": the PyTorch CUDA wheel brings its own cuBLAS, cuDNN
# etc. as nvidia-* wheels, so the runtime image's copies would be gigabytes of dead weight. The base
# image still sets what the NVIDIA container toolkit needs (NVIDIA_VISIBLE_DEVICES, the
# driver-capabilities variable) to mount the host driver. The host driver must support CUDA 12.8.

# -- build: a virtualenv with torch's CUDA build, the locked dependencies and the project --------
FROM nvidia/cuda:12.8.1-base-ubuntu24.04 AS build

ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Ubuntu's archive keeps only the newest build of a package, so an exact apt pin would stop
# building at the next security update; the base image tag pins the release instead.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3.12 python3.12-venv \
    && rm -rf /var/lib/apt/lists/*

RUN python3.12 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
COPY requirements.lock ./
# torch first, from PyTorch's CUDA 12.8 index: "torch==2.13.0" accepts its "+cu128" build, so the
# lock's pin is kept and the second install leaves it alone while pinning everything else.
RUN pip install --index-url https://download.pytorch.org/whl/cu128 torch==2.13.0 \
    && pip install -r requirements.lock \
    && pip install setuptools==84.2.1

COPY pyproject.toml README.md ./
COPY model ./model
COPY server ./server
COPY client ./client
COPY particlepose ./particlepose
# --no-deps: every dependency came from the lock above; --no-build-isolation: build with the
# pinned setuptools instead of whatever is newest.
RUN pip install --no-deps --no-build-isolation . \
    && python -c "import server.app, torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"

# The bundled objects and model. chmod here because COPY keeps the build context's modes, and a
# checkout made under umask 077 would leave them unreadable to the runtime's non-root user.
COPY assets/objects /opt/particlepose/assets/objects
COPY assets/model/default.json assets/model/default.safetensors /opt/particlepose/assets/model/
# The latent tables of the bundled model and objects, so that start-up encodes none of them.
COPY assets/model/default.latents /opt/particlepose/assets/model/default.latents
# The model bundles (`--model ycbv`); the default one points at the model and objects above.
COPY assets/bundles /opt/particlepose/assets/bundles
RUN chmod -R a+rX,go-w /opt/particlepose

# -- runtime -------------------------------------------------------------------------------------
FROM nvidia/cuda:12.8.1-base-ubuntu24.04

ENV DEBIAN_FRONTEND=noninteractive
# Same reason as in the build stage for not pinning the apt version.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3.12 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --gid 10001 particlepose \
    && useradd --no-log-init --uid 10001 --gid 10001 --create-home --shell /usr/sbin/nologin particlepose

# The venv's python links to /usr/bin/python3.12, which both stages install from the same archive.
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/particlepose /opt/particlepose

ENV PATH=/opt/venv/bin:$PATH \
    HOME=/home/particlepose \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PARTICLEPOSE_BUNDLES=/opt/particlepose/assets/bundles

# Numeric, so that Kubernetes' runAsNonRoot can verify it without reading /etc/passwd.
USER 10001
WORKDIR /home/particlepose

# gRPC and Prometheus metrics: server/settings.py's default port and metrics_port.
EXPOSE 50051 9464

# grpc.health.v1 Check of the whole server (""): SERVING only after the warm-up estimate, and
# NOT_SERVING again while it drains on SIGTERM. Plaintext: a server run with --tls-cert needs its
# own check. The start period covers loading the model and the warm-up (slow on a CPU).
HEALTHCHECK --interval=30s --timeout=10s --start-period=300s --retries=3 \
    CMD ["python", "-c", "import sys, grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; r = g.HealthStub(grpc.insecure_channel('127.0.0.1:50051')).Check(h.HealthCheckRequest(service=''), timeout=5); sys.exit(0 if r.status == h.HealthCheckResponse.SERVING else 1)"]

# The server listens on 127.0.0.1 by default, which no one outside a container can reach: bind
# every interface here. The paths point at the bundled assets, since the server's defaults are
# relative to a source tree. Arguments after the image name are appended, so they override these;
# and being flags, these override a --config file's values for the same five settings.
ENTRYPOINT ["particlepose", "serve", "--device", "auto", "--host", "0.0.0.0", "--metrics-host", "0.0.0.0", "--objects", "/opt/particlepose/assets/objects", "--checkpoint", "/opt/particlepose/assets/model/default.safetensors"]
