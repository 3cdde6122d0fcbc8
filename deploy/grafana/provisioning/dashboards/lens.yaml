# Grafana dashboard provisioning: every JSON file in the folder compose mounts from deploy/grafana/dashboards.
apiVersion: 1
providers:
  - name: lens-farm
    orgId: 1
    folder: LENS farm
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
