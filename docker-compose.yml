# LENS farm on one machine: the API, PostgreSQL, Redis, SeaweedFS (S3), GPU workers, a CPU worker and the trainer.
#
#   cp .env.example .env && $EDITOR .env        # every secret is required; nothing has a default
#   docker compose up -d --build                # one GPU: gpu-worker-0 only
#   docker compose --profile multi-gpu up -d    # two GPUs: gpu-worker-0 and gpu-worker-1
#   docker compose --profile monitoring up -d   # adds Prometheus (127.0.0.1:9090), Grafana (127.0.0.1:3000), Flower
#   docker compose exec api lens admin create-key --name me
#
# One service per GPU: `docker compose up --scale` copies a service with the same device reservation, so it cannot
# give each copy its own GPU. Each gpu-worker-N below is the `x-gpu-worker` anchor plus its own device id; for a
# third GPU add `gpu-worker-2` the same way (device_ids ["2"], --name gpu-worker-2@%h). docs/deploy.md has sizing.
#
# tests/compose_launcher.py starts the application services' commands below as local processes (tests/deploy and
# tests/workers/test_workers_farm.py), so these are the commands the test suite runs.

name: lens-farm

x-lens-env: &lens-env
  LENS_ENV: production
  LENS_SECRET_KEY: ${LENS_SECRET_KEY:?set LENS_SECRET_KEY in .env (at least 32 characters, e.g. openssl rand -hex 32)}
  LENS_DATABASE_URL: postgresql+psycopg://lens:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/lens
  LENS_BROKER_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}@redis:6379/0
  LENS_STORAGE_URL: s3://${S3_BUCKET:-lens-farm}/farm
  LENS_S3_ENDPOINT_URL: http://seaweedfs:8333
  LENS_DATA_DIR: /var/lib/lens
  AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY in .env}
  AWS_SECRET_ACCESS_KEY: ${S3_SECRET_KEY:?set S3_SECRET_KEY in .env}

x-worker-env: &worker-env
  <<: *lens-env
  LENS_VISIBILITY_TIMEOUT_S: "21600"
  LENS_HEARTBEAT_INTERVAL_S: "5"
  LENS_HEARTBEAT_MAX_AGE_S: "60"
  LENS_TORCH_THREADS: "1"
  LENS_METRICS_PORT: "9808"  # each worker's Prometheus metrics (the `prometheus` service scrapes them)

x-worker-healthcheck: &worker-healthcheck
  test: ["CMD", "python", "-m", "workers.health", "/tmp/lens-worker.alive", "--max-age", "60"]
  interval: 15s
  timeout: 10s
  retries: 3
  start_period: 120s

x-infra-ready: &infra-ready
  postgres:
    condition: service_healthy
  redis:
    condition: service_healthy
  create-bucket:
    condition: service_completed_successfully

x-worker-depends: &worker-depends
  <<: *infra-ready
  api:
    condition: service_healthy  # the API is healthy once `migrate` has brought the schema to the newest revision

x-worker-image: &worker-image
  image: lens-farm/worker:${IMAGE_TAG:-0.1.0}
  build:
    context: .
    dockerfile: deploy/worker.Dockerfile

x-gpu-worker: &gpu-worker
  <<: *worker-image
  environment: *worker-env
  init: true
  restart: unless-stopped
  # SIGTERM is Celery's warm shutdown: the chunk being rendered finishes (docs/deploy.md sizes chunks to fit).
  stop_grace_period: 15m
  healthcheck: *worker-healthcheck
  depends_on: *worker-depends

services:
  postgres:
    image: postgres:17.6-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: lens
      POSTGRES_DB: lens
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "--username", "lens", "--dbname", "lens"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 20s

  redis:
    image: redis:8.2.1-bookworm
    restart: unless-stopped
    # appendonly: queued tasks survive a restart; noeviction: a full Redis refuses new tasks instead of dropping some.
    command:
      - redis-server
      - --appendonly
      - "yes"
      - --maxmemory-policy
      - noeviction
      - --requirepass
      - ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}
    environment:
      REDISCLI_AUTH: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 5s
      retries: 10

  seaweedfs:
    image: chrislusf/seaweedfs:4.48
    restart: unless-stopped
    command: ["server", "-dir=/data", "-s3", "-s3.port=8333", "-s3.config=/etc/seaweedfs/s3.json"]
    configs:
      - source: seaweedfs-s3
        target: /etc/seaweedfs/s3.json
    volumes:
      - seaweedfs-data:/data
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8333/healthz"]
      interval: 5s
      timeout: 5s
      retries: 20
      start_period: 30s

  create-bucket:
    image: lens-farm/api:${IMAGE_TAG:-0.1.0}
    build:
      context: .
      dockerfile: deploy/api.Dockerfile
    command: ["python", "deploy/create_bucket.py", "--wait-s", "60"]
    environment: *lens-env
    restart: "no"
    depends_on:
      seaweedfs:
        condition: service_healthy

  migrate:  # one-shot: the job store's schema to the newest Alembic revision (`lens admin migrate`)
    image: lens-farm/api:${IMAGE_TAG:-0.1.0}
    build:
      context: .
      dockerfile: deploy/api.Dockerfile
    command: ["lens", "admin", "migrate"]
    environment: *lens-env
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  api:
    image: lens-farm/api:${IMAGE_TAG:-0.1.0}
    build:
      context: .
      dockerfile: deploy/api.Dockerfile
    command: ["uvicorn", "--factory", "services.api.main:create_app", "--host", "0.0.0.0", "--port", "8000",
              "--timeout-graceful-shutdown", "30"]
    environment:
      <<: *lens-env
      LENS_MIGRATE_ON_START: "false"  # `migrate` did it; the API refuses a schema that is not the newest
    restart: unless-stopped
    ports:
      - "${API_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 3
      start_period: 30s
    depends_on:
      <<: *infra-ready
      migrate:
        condition: service_completed_successfully

  gpu-worker-0:
    <<: *gpu-worker
    command: ["lens", "worker", "--queues", "gpu", "--concurrency", "1", "--name", "gpu-worker-0@%h",
              "--heartbeat-file", "/tmp/lens-worker.alive"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["0"]
              capabilities: [gpu]

  gpu-worker-1:
    <<: *gpu-worker
    profiles: [multi-gpu]
    command: ["lens", "worker", "--queues", "gpu", "--concurrency", "1", "--name", "gpu-worker-1@%h",
              "--heartbeat-file", "/tmp/lens-worker.alive"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["1"]
              capabilities: [gpu]

  # CPU steps (validation, density volume, virtual cameras, planning, finalising). No device reservation, so this
  # one scales with `docker compose up --scale cpu-worker=N`; each copy runs one task at a time in its own process.
  cpu-worker:
    <<: *worker-image
    command: ["lens", "worker", "--queues", "cpu", "--concurrency", "1", "--name", "cpu-worker@%h",
              "--heartbeat-file", "/tmp/lens-worker.alive"]
    environment: *worker-env
    init: true
    restart: unless-stopped
    stop_grace_period: 10m
    healthcheck: *worker-healthcheck
    depends_on: *worker-depends

  trainer:
    image: lens-farm/trainer:${IMAGE_TAG:-0.1.0}
    build:
      context: .
      dockerfile: deploy/trainer.Dockerfile
    command: ["lens", "trainer", "--concurrency", "1", "--name", "trainer@%h",
              "--heartbeat-file", "/tmp/lens-worker.alive"]
    environment: *worker-env
    init: true
    restart: unless-stopped
    stop_grace_period: 15m
    healthcheck: *worker-healthcheck
    depends_on: *worker-depends
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["${TRAINER_GPU:-0}"]
              capabilities: [gpu]

  flower:
    image: mher/flower:2.0.1
    profiles: [monitoring]
    command: ["celery", "flower", "--port=5555", "--purge_offline_workers=300"]
    environment:
      CELERY_BROKER_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}@redis:6379/0
    # Flower can revoke tasks and stop workers: published on the host's loopback only (ssh -L 5555:127.0.0.1:5555).
    ports:
      - "127.0.0.1:${FLOWER_PORT:-5555}:5555"
    depends_on:
      redis:
        condition: service_healthy

  # Profile monitoring: Prometheus scrapes the API and every worker (deploy/prometheus/prometheus.yml); Grafana shows
  # the provisioned LENS dashboard (deploy/grafana). Both on the host's loopback only (ssh -L 3000:127.0.0.1:3000).
  prometheus:
    image: prom/prometheus:v3.5.0
    profiles: [monitoring]
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--storage.tsdb.retention.time=${PROMETHEUS_RETENTION:-15d}"]
    configs:
      - source: prometheus-config
        target: /etc/prometheus/prometheus.yml
      - source: prometheus-api-key
        target: /etc/prometheus/lens-api-key
    volumes:
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:${PROMETHEUS_PORT:-9090}:9090"
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 5s
      retries: 10

  grafana:
    image: grafana/grafana:12.1.1
    profiles: [monitoring]
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in .env}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/lens-farm.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:${GRAFANA_PORT:-3000}:3000"
    restart: unless-stopped
    depends_on:
      prometheus:
        condition: service_healthy

configs:
  prometheus-config:
    file: ./deploy/prometheus/prometheus.yml
  prometheus-api-key:
    # An API key for the scrape (`docker compose exec api lens admin create-key --name prometheus`); until it is
    # set the lens-api target answers 401 (up == 0) while the workers are scraped.
    content: ${PROMETHEUS_API_KEY:-no-key-set}
  seaweedfs-s3:
    content: |
      {
        "identities": [
          {
            "name": "lens",
            "credentials": [{"accessKey": "${S3_ACCESS_KEY:?set S3_ACCESS_KEY in .env}",
                             "secretKey": "${S3_SECRET_KEY:?set S3_SECRET_KEY in .env}"}],
            "actions": ["Admin", "Read", "Write", "List", "Tagging"]
          }
        ]
      }

volumes:
  postgres-data:
  redis-data:
  seaweedfs-data:
  prometheus-data:
  grafana-data:
