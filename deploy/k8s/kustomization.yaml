# LENS farm on Kubernetes: `kubectl apply -k deploy/k8s` (or `kubectl apply -f deploy/k8s/` file by file).
# Needs KEDA (ScaledObject), the Prometheus Operator (ServiceMonitor) and the NVIDIA device plugin (nvidia.com/gpu). PostgreSQL, Redis and the S3 store are
# yours (managed services or their own charts); point config.yaml and secrets.yaml at them. See docs/deploy.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: lens
resources:
  - namespace.yaml
  - config.yaml
  - secrets.yaml
  - migrate-job.yaml
  - api.yaml
  - gpu-worker.yaml
  - cpu-worker.yaml
  - trainer.yaml
  - monitoring.yaml
images:
  - name: lens-farm/api
    newTag: "0.1.0"
  - name: lens-farm/worker
    newTag: "0.1.0"
  - name: lens-farm/trainer
    newTag: "0.1.0"
