# Prometheus Operator scrape targets: the API's /metrics (with an API key) and every worker's metrics port.
# Your Prometheus resource must select these ServiceMonitors: add the labels its serviceMonitorSelector asks for
# (e.g. `release: kube-prometheus-stack`). docs/deploy.md, "Monitoring", lists the metrics and the dashboard.
#
# The workers: one headless Service over every worker pod (label lens.farm/metrics: worker), so each pod is its own
# target as KEDA scales the GPU workers.
apiVersion: v1
kind: Service
metadata:
  name: lens-worker-metrics
  namespace: lens
  labels:
    app.kubernetes.io/name: lens-worker-metrics
    app.kubernetes.io/part-of: lens-farm
spec:
  clusterIP: None
  selector:
    lens.farm/metrics: worker
  ports:
    - name: metrics
      port: 9808
      targetPort: metrics
---
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: lens-workers
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: lens-worker-metrics
  endpoints:
    - port: metrics
      path: /metrics
      interval: 30s
---
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: lens-api
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: lens-api
  endpoints:
    - port: http
      path: /metrics
      interval: 30s
      authorization:
        type: Bearer
        credentials:
          name: lens-metrics-key
          key: token
