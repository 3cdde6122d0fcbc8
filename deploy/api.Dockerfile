# syntax=docker/dockerfile:1
# The LENS farm API: FastAPI under uvicorn, and the `lens admin` commands. No torch (the base install is torch-free;
# torch is the `worker` extra), so the image stays small and starts fast.
#
#   docker build -f deploy/api.Dockerfile -t lens-farm/api:0.1.0 .
#
# Build context: the repository root (deploy/api.Dockerfile.dockerignore keeps it to the sources).

ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY requirements/api.txt requirements/api.txt
COPY lens_core lens_core
COPY lens_client lens_client
COPY lens_pictures lens_pictures
COPY services services
COPY workers workers
RUN pip install -r requirements/api.txt \
 && pip install --no-deps . \
 && pip check \
 && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)" \
 && python -c "import services.api.main, services.cli" \
 && lens admin migrate history

FROM ${PYTHON_IMAGE} AS runtime
RUN groupadd --system --gid 10001 lens \
 && useradd --system --uid 10001 --gid lens --home-dir /home/lens --create-home --shell /usr/sbin/nologin lens \
 && install -d -o lens -g lens /var/lib/lens
COPY --from=build /opt/venv /opt/venv
COPY deploy/create_bucket.py /opt/lens/deploy/create_bucket.py
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    LENS_DATA_DIR=/var/lib/lens
WORKDIR /opt/lens
USER 10001:10001
EXPOSE 8000
CMD ["uvicorn", "--factory", "services.api.main:create_app", "--host", "0.0.0.0", "--port", "8000", "--timeout-graceful-shutdown", "30"]
