# Every setting of `sea-serve serve` is a SEA_* variable; the Deployment loads all of these.
apiVersion: v1
kind: ConfigMap
metadata:
  name: sea-serve
data:
  SEA_MODEL: /app/models/sea-tiny
  SEA_HTTP_ADDR: 0.0.0.0:8080
  SEA_GRPC_ADDR: 0.0.0.0:50051
  SEA_LOG_FORMAT: json
  # One instance using both cores (docs/benchmarks.md: ONNX Runtime parallelises a batch well).
  SEA_INSTANCES: "1"
  SEA_MAX_BATCH_SIZE: "8"
  SEA_MAX_QUEUE_DELAY_US: "0"
  SEA_MAX_QUEUE_SIZE: "64"
  SEA_DRAIN_TIMEOUT_S: "20"
  # Request data within the 512Mi limit beside the model (~100 MiB): decoded images and
  # heatmaps of the requests in flight (docs/reliability.md); 24 MP images decode in 168 MB.
  SEA_MEMORY_BUDGET_MB: "256"
  SEA_MAX_PIXELS: "24000000"
  SEA_DRAIN_GRACE_MS: "500"
