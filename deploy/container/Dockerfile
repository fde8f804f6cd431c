# Pomona runtime image: every service and the router, onnxruntime on the CPU, no torch.
#
#   docker build -f deploy/container/Dockerfile -t pomona:latest .      (from the repository root)
#   docker run --rm pomona:latest services.recognition --print-config
#
# One image for all services: the command picks the module (see compose.yaml). The shipped models
# (models/*.onnx) are baked in; mount another folder on /opt/pomona/models to swap them.
FROM python:3.11-slim-bookworm

# libusb: open3d's (and RealSense's) runtime dependency; libgomp1: OpenMP of onnxruntime/open3d;
# libgl1: open3d's import needs libGL even headless.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --system --uid 10001 --create-home --home-dir /var/lib/pomona pomona \
    && install -d -o pomona -g pomona /var/lib/pomona/arm_controller
# /var/lib/pomona/arm_controller: the arm's safety state (compose mounts the named volume arm-state there;
# a fresh volume takes this folder's owner, so the service can write it).

WORKDIR /opt/pomona
# README.m[d]: copied when present (pyproject names it as the long description).
COPY pyproject.toml README.m[d] ./
COPY proto proto
COPY services services
COPY deploy/pipeline.toml deploy/pipeline.toml
# exporters/ (the torch side) is not copied: nothing under services/ or proto/ imports it.
# Runtime dependencies only (the `train` extra would bring torch).
RUN pip install --no-cache-dir .

COPY models models
COPY deploy/config /etc/pomona
COPY deploy/zenoh /etc/pomona/zenoh

ENV POMONA_MODELS_DIR=/opt/pomona/models \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
USER pomona
# 7447: the router; 9101-9106: /metrics of the services (each container serves its own one).
EXPOSE 7447 9101-9106
# The services stop cleanly on SIGTERM within 2 s (compose's stop_grace_period is 5 s).
STOPSIGNAL SIGTERM
ENTRYPOINT ["python", "-m"]
CMD ["services.cli", "--help"]
