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
  SEA_DRAIN_GRACE_MS: "500"
