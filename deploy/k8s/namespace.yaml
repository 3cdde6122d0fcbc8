apiVersion: v1
kind: Namespace
metadata:
  name: lens
  labels:
    app.kubernetes.io/part-of: lens-farm
