# A sea bundle served by the sea-serve runtime. storageUri: any KServe storage (s3://,
# gs://, pvc://...) holding a bundle directory (manifest.json, vision.onnx, text.onnx,
# tokenizer.json); KServe downloads it to /mnt/models.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: sea-tiny
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 10
    scaleMetric: cpu
    scaleTarget: 70
    model:
      modelFormat:
        name: sea-bundle
      runtime: sea-serve
      protocolVersion: v2
      storageUri: pvc://sea-models/sea-tiny
