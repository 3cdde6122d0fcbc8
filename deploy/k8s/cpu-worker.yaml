# CPU workers: scene validation, density volumes, virtual cameras, render planning and finalising. One task at a
# time per pod (the solo pool, one torch thread); scale with replicas. These steps take seconds to minutes; 600 s
# of grace lets one finish.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lens-cpu-worker
  namespace: lens
  labels:
    app.kubernetes.io/name: lens-cpu-worker
    app.kubernetes.io/component: cpu-worker
    app.kubernetes.io/part-of: lens-farm
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: lens-cpu-worker
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lens-cpu-worker
        app.kubernetes.io/component: cpu-worker
        app.kubernetes.io/part-of: lens-farm
        lens.farm/metrics: worker  # selected by the lens-worker-metrics Service (monitoring.yaml)
    spec:
      terminationGracePeriodSeconds: 600
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: cpu-worker
          image: lens-farm/worker:0.1.0
          command: ["lens", "worker", "--queues", "cpu", "--concurrency", "1", "--name", "cpu-worker@%h", "--heartbeat-file", "/tmp/lens-worker.alive"]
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
              cpu: "1"
              memory: 4Gi
            limits:
              memory: 8Gi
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
            sizeLimit: 20Gi  # the worker cache: scenes, checkpoints, datasets (LENS_DATA_DIR/worker-cache)
