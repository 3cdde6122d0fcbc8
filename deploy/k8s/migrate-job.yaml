# The job store's schema to the newest Alembic revision (`lens admin migrate`). Run it before rolling out a new API
# image (`kubectl -n lens delete job lens-migrate --ignore-not-found && kubectl apply -k deploy/k8s`); the API pods
# have LENS_MIGRATE_ON_START=false and stay unready (they refuse to start) until the schema is current.
apiVersion: batch/v1
kind: Job
metadata:
  name: lens-migrate
  namespace: lens
  labels:
    app.kubernetes.io/name: lens-migrate
    app.kubernetes.io/component: migrate
    app.kubernetes.io/part-of: lens-farm
spec:
  backoffLimit: 6
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lens-migrate
        app.kubernetes.io/component: migrate
        app.kubernetes.io/part-of: lens-farm
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: migrate
          image: lens-farm/api:0.1.0
          command: ["lens", "admin", "migrate"]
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
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
