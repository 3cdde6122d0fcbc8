# The trainer service: CoordiNet training jobs from the `train` queue, one at a time, on one GPU. Training checks
# the cancel flag as it goes but does not stop on SIGTERM; 900 s of grace covers the end of a short run, a longer
# one is redelivered and trains again (docs/deploy.md, "Scaling down").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lens-trainer
  namespace: lens
  labels:
    app.kubernetes.io/name: lens-trainer
    app.kubernetes.io/component: trainer
    app.kubernetes.io/part-of: lens-farm
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: lens-trainer
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lens-trainer
        app.kubernetes.io/component: trainer
        app.kubernetes.io/part-of: lens-farm
        lens.farm/metrics: worker  # selected by the lens-worker-metrics Service (monitoring.yaml)
    spec:
      terminationGracePeriodSeconds: 900
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: trainer
          image: lens-farm/trainer:0.1.0
          command: ["lens", "trainer", "--concurrency", "1", "--name", "trainer@%h", "--heartbeat-file", "/tmp/lens-worker.alive"]
          ports:
            - name: metrics
              containerPort: 9808  # LENS_METRICS_PORT (config.yaml)
          envFrom:
            - configMapRef:
                name: lens-config
            - configMapRef:
                name: lens-worker-config
            - secretRef:
                name: lens-api-secret
            - secretRef:
                name: lens-database
            - secretRef:
                name: lens-broker
            - secretRef:
                name: lens-s3
          startupProbe:
            exec:
              command: ["python", "-m", "workers.health", "/tmp/lens-worker.alive", "--max-age", "60"]
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 30
          readinessProbe:
            exec:
              command: ["python", "-m", "workers.health", "/tmp/lens-worker.alive", "--max-age", "60"]
            periodSeconds: 30
            timeoutSeconds: 10
            failureThreshold: 2
          livenessProbe:
            exec:
              command: ["python", "-m", "workers.health", "/tmp/lens-worker.alive", "--max-age", "60"]
            periodSeconds: 30
            timeoutSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: data
              mountPath: /var/lib/lens
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
        - name: data
          emptyDir:
            sizeLimit: 50Gi  # the worker cache: scenes, checkpoints, datasets (LENS_DATA_DIR/worker-cache)
