# Scale on CPU: the model keeps every core busy at capacity, so CPU tracks load closely.
# (Scaling on sea_queue_depth needs a custom-metrics adapter; see docs/deploy.md.)
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: sea-serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: sea-serve
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
