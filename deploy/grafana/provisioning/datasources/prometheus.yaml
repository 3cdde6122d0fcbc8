# Grafana datasource provisioning: the compose Prometheus, under the uid the LENS dashboard's panels name.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: lens-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 15s
