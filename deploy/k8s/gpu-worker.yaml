# GPU render workers: one pod per GPU, one task at a time (`--concurrency 1`), scaled by KEDA on the gpu queue.
# terminationGracePeriodSeconds: Kubernetes sends SIGTERM, Celery's warm shutdown lets the running task finish, then
# SIGKILL comes after the grace period. 900 s is 3x the longest render chunk docs/deploy.md sizes for (a chunk of
# at most 5 minutes: pick `chunk_size` so chunk_size x seconds per view stays under 300 s). A chunk cut off anyway
# is redelivered and resumes: views already stored are skipped. NeRF training runs longer than any grace period;
# it is redelivered and trains again (see docs/deploy.md, "Scaling down").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lens-gpu-worker
  namespace: lens
  labels:
    app.kubernetes.io/name: lens-gpu-worker
    app.kubernetes.io/component: gpu-worker
    app.kubernetes.io/part-of: lens-farm
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: lens-gpu-worker
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lens-gpu-worker
        app.kubernetes.io/component: gpu-worker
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
        - name: gpu-worker
          image: lens-farm/worker:0.1.0
          command: ["lens", "worker", "--queues", "gpu", "--concurrency", "1", "--name", "gpu-worker@%h", "--heartbeat-file", "/tmp/lens-worker.alive"]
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
---
# KEDA scales lens-gpu-worker on the tasks waiting in the `gpu` queue. Celery's Redis transport keeps one list per
# priority step: with the farm's steps 0..9 and separator ":" (services/contracts.py BROKER_TRANSPORT_OPTIONS) the
# queue is the lists gpu, gpu:1, ..., gpu:9 (a non-empty LENS_BROKER_KEY_PREFIX goes in front of each). One trigger
# per list, summed by the formula into one metric: one GPU worker per waiting task, between 1 and 16.
# Running tasks are not in these lists (they wait in Redis's `unacked` hash), hence the slow scale-down below.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: lens-gpu-worker
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
spec:
  scaleTargetRef:
    name: lens-gpu-worker
  pollingInterval: 15
  cooldownPeriod: 900
  minReplicaCount: 1
  maxReplicaCount: 16
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleUp:
          stabilizationWindowSeconds: 0
          policies:
            - type: Pods
              value: 4
              periodSeconds: 60
        scaleDown:
          stabilizationWindowSeconds: 900
          policies:
            - type: Pods
              value: 1
              periodSeconds: 300
    scalingModifiers:
      formula: "gpu_p0 + gpu_p1 + gpu_p2 + gpu_p3 + gpu_p4 + gpu_p5 + gpu_p6 + gpu_p7 + gpu_p8 + gpu_p9"
      target: "1"
      activationTarget: "0"
      metricType: AverageValue
  triggers:
    - type: redis
      name: gpu_p0
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p1
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:1"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p2
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:2"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p3
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:3"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p4
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:4"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p5
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:5"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p6
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:6"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p7
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:7"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p8
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:8"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
    - type: redis
      name: gpu_p9
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: "gpu:9"
        listLength: "1"
        databaseIndex: "0"
      authenticationRef:
        name: lens-redis-auth
---
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: lens-redis-auth
  namespace: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
spec:
  secretTargetRef:
    - parameter: password
      name: lens-broker
      key: REDIS_PASSWORD
