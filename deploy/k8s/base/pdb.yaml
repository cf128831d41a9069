apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sea-serve
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: sea-serve
