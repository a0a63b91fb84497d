# Grafana dashboard providers: forgetful's own dashboards (from deploy/grafana/dashboards) and the
# dashboards Ray generates for its cluster under the head's temp dir (shared read-only).
apiVersion: 1
providers:
  - name: forgetful
    folder: forgetful
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/forgetful
  - name: ray
    folder: Ray
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /tmp/ray/session_latest/metrics/grafana/dashboards
