# Placeholders only: replace every REPLACE_ME (or create these Secrets with `kubectl create secret generic` and drop
# this file from kustomization.yaml). With LENS_ENV=production the API and the workers refuse to start while
# LENS_SECRET_KEY is shorter than 32 characters, so the placeholder cannot go live by mistake.
apiVersion: v1
kind: Secret
metadata:
  name: lens-api-secret
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
type: Opaque
stringData:
  LENS_SECRET_KEY: REPLACE_ME
---
apiVersion: v1
kind: Secret
metadata:
  name: lens-database
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
type: Opaque
stringData:
  LENS_DATABASE_URL: postgresql+psycopg://lens:REPLACE_ME@postgres.lens.svc.cluster.local:5432/lens
---
apiVersion: v1
kind: Secret
metadata:
  name: lens-broker
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
type: Opaque
stringData:
  LENS_BROKER_URL: redis://:REPLACE_ME@redis.lens.svc.cluster.local:6379/0
  REDIS_PASSWORD: REPLACE_ME
---
apiVersion: v1
kind: Secret
metadata:
  name: lens-s3
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
type: Opaque
stringData:
  AWS_ACCESS_KEY_ID: REPLACE_ME
  AWS_SECRET_ACCESS_KEY: REPLACE_ME
---
# The API key Prometheus sends to the API's /metrics (lens-api ServiceMonitor, monitoring.yaml). Create it once the
# API runs: kubectl -n lens exec deploy/lens-api -- lens admin create-key --name prometheus
apiVersion: v1
kind: Secret
metadata:
  name: lens-metrics-key
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
type: Opaque
stringData:
  token: REPLACE_ME
