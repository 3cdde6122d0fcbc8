# The API: stateless, scale with replicas. Liveness is /healthz (the process answers), readiness /readyz (database,
# broker and store answer). The lens-migrate Job migrates the job store's schema; the API only checks that it is the
# newest revision at start-up (LENS_MIGRATE_ON_START=false in config.yaml) and refuses to start otherwise.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lens-api
  namespace: lens
  labels:
    app.kubernetes.io/name: lens-api
    app.kubernetes.io/component: api
    app.kubernetes.io/part-of: lens-farm
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: lens-api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lens-api
        app.kubernetes.io/component: api
        app.kubernetes.io/part-of: lens-farm
    spec:
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: api
          image: lens-farm/api:0.1.0
          command: ["uvicorn", "--factory", "services.api.main:create_app", "--host", "0.0.0.0", "--port", "8000",
                    "--timeout-graceful-shutdown", "30"]
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: lens-config
          env:
            - name: LENS_SECRET_KEY
              valueFrom:
                secretKeyRef:
                  name: lens-api-secret
                  key: LENS_SECRET_KEY
            - name: LENS_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: lens-database
                  key: LENS_DATABASE_URL
            - name: LENS_BROKER_URL
              valueFrom:
                secretKeyRef:
                  name: lens-broker
                  key: LENS_BROKER_URL
            - name: AWS_ACCESS_KEY_ID
              valueFrom:
                secretKeyRef:
                  name: lens-s3
                  key: AWS_ACCESS_KEY_ID
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom:
                secretKeyRef:
                  name: lens-s3
                  key: AWS_SECRET_ACCESS_KEY
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              memory: 2Gi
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
            sizeLimit: 10Gi  # scene uploads (up to LENS_MAX_UPLOAD_BYTES, 4 GiB) are spooled here
        - name: data
          emptyDir:
            sizeLimit: 1Gi
---
apiVersion: v1
kind: Service
metadata:
  name: lens-api
  namespace: lens
  labels:
    app.kubernetes.io/name: lens-api
    app.kubernetes.io/part-of: lens-farm
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: lens-api
  ports:
    - name: http
      port: 80
      targetPort: http
