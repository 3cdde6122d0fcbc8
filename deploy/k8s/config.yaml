# Settings every farm process reads (LENS_* variables, services/settings.py and workers/settings.py).
apiVersion: v1
kind: ConfigMap
metadata:
  name: lens-config
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
data:
  LENS_ENV: production
  LENS_STORAGE_URL: s3://lens-farm/farm
  LENS_S3_ENDPOINT_URL: http://seaweedfs-s3.lens.svc.cluster.local:8333
  LENS_DATA_DIR: /var/lib/lens
  LENS_MIGRATE_ON_START: "false"  # the lens-migrate Job migrates; the API refuses an older schema
---
# Knobs only workers and the trainer read. REDIS_ADDRESS is for KEDA's redis triggers (gpu-worker.yaml); keep it the
# host:port of LENS_BROKER_URL (secrets.yaml).
apiVersion: v1
kind: ConfigMap
metadata:
  name: lens-worker-config
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
data:
  LENS_VISIBILITY_TIMEOUT_S: "21600"
  LENS_HEARTBEAT_INTERVAL_S: "5"
  LENS_HEARTBEAT_MAX_AGE_S: "60"
  LENS_TORCH_THREADS: "1"
  LENS_METRICS_PORT: "9808"  # each worker's Prometheus metrics (the containers' `metrics` port, monitoring.yaml)
  REDIS_ADDRESS: redis.lens.svc.cluster.local:6379
