# Grafana dashboard provisioning: load the JSON dashboards of deploy/grafana/dashboards,
# mounted into the Grafana container at /var/lib/grafana/dashboards.
apiVersion: 1

providers:
  - name: hypereyes
    orgId: 1
    folder: HyperEyes
    type: file
    disableDeletion: false
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
