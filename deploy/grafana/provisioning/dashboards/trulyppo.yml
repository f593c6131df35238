# Grafana dashboard provisioning: loads deploy/grafana/dashboards/*.json, mounted in the
# container at /var/lib/grafana/dashboards.
apiVersion: 1

providers:
  - name: trulyppo
    orgId: 1
    folder: trulyppo
    type: file
    disableDeletion: false
    allowUiUpdates: true
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
