# sea-serve as a KServe custom runtime speaking the Open Inference Protocol v2 (docs/oip.md)
# on the ports KServe uses for custom runtimes: REST on 8080, gRPC (h2c) on 8081.
apiVersion: serving.kserve.io/v1alpha1
kind: ServingRuntime
metadata:
  name: sea-serve
spec:
  supportedModelFormats:
    - name: sea-bundle
      version: "1"
      autoSelect: true
  protocolVersions:
    - v2
    - grpc-v2
  containers:
    - name: kserve-container
      image: ghcr.io/sea-serve/sea-serve:0.1.0
      args: ["serve"]
      env:
        # KServe's storage initializer places the model (a sea bundle directory) here.
        - name: SEA_MODEL
          value: /mnt/models
        - name: SEA_HTTP_ADDR
          value: 0.0.0.0:8080
        - name: SEA_GRPC_ADDR
          value: 0.0.0.0:8081
        - name: SEA_LOG_FORMAT
          value: json
      ports:
        - name: h2c
          containerPort: 8081
          protocol: TCP
      resources:
        requests:
          cpu: "2"
          memory: 256Mi
        limits:
          cpu: "2"
          memory: 512Mi
      readinessProbe:
        httpGet:
          path: /v2/health/ready
          port: 8080
        periodSeconds: 5
