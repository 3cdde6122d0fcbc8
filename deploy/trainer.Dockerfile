# syntax=docker/dockerfile:1
# The LENS trainer service (`lens trainer`): CoordiNet training jobs from the `train` queue, on the GPU when one is
# visible. Same torch build as the worker image (see deploy/worker.Dockerfile for the CUDA notes); its own image so
# it can be rolled out, scaled and given resources apart from the render farm.
#
#   docker build -f deploy/trainer.Dockerfile -t lens-farm/trainer:0.1.0 .
#
# Build context: the repository root (deploy/trainer.Dockerfile.dockerignore keeps it to the sources).

ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ARG PIP_EXTRA_INDEX_URL
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY requirements/worker.txt requirements/worker.txt
COPY lens_core lens_core
COPY lens_client lens_client
COPY lens_pictures lens_pictures
COPY services services
COPY workers workers
RUN pip install -r requirements/worker.txt \
 && pip install --no-deps '.[worker]' \
 && pip check \
 && python -c "import torch, torchvision, workers.trainer.tasks, workers.health; print('torch', torch.__version__, 'cuda', torch.version.cuda)"

FROM ${PYTHON_IMAGE} AS runtime
RUN groupadd --system --gid 10001 lens \
 && useradd --system --uid 10001 --gid lens --home-dir /home/lens --create-home --shell /usr/sbin/nologin lens \
 && install -d -o lens -g lens /var/lib/lens
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    LENS_DATA_DIR=/var/lib/lens \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility
WORKDIR /opt/lens
USER 10001:10001
HEALTHCHECK --interval=15s --timeout=10s --start-period=120s --retries=3 \
  CMD ["python", "-m", "workers.health", "/tmp/lens-worker.alive", "--max-age", "60"]
CMD ["lens", "trainer", "--concurrency", "1", "--heartbeat-file", "/tmp/lens-worker.alive"]
