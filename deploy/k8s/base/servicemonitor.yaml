# Prometheus Operator: scrape /metrics on the http port every 15 s.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: sea-serve
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: sea-serve
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
