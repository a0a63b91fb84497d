# Grafana datasource: the compose Prometheus. The uid is what the forgetful dashboard's
# datasource variable defaults to; the name is what Ray's generated dashboards look for
# (RAY_PROMETHEUS_NAME on the Ray head).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s       # the scrape interval, so $__rate_interval is never too short
      httpMethod: POST
