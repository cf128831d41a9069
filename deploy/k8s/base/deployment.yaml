apiVersion: apps/v1
kind: Deployment
metadata:
  name: sea-serve
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: sea-serve
  strategy:
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sea-serve
    spec:
      # > preStop sleep (5 s) + SEA_DRAIN_TIMEOUT_S (20 s) + grace: the drain always finishes.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sea-serve
          image: ghcr.io/sea-serve/sea-serve:0.1.0
          args: ["serve"]
          envFrom:
            - configMapRef:
                name: sea-serve
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # Sized from docs/benchmarks.md (sea-tiny, 2 vCPU: ~350 req/s, peak RSS 155-175 MB).
          resources:
            requests:
              cpu: "2"
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 512Mi
          # Model load + warm-up: readiness only after it; the startup probe allows 2 minutes.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            failureThreshold: 3
          lifecycle:
            # Let endpoints drop the pod before SIGTERM starts the drain.
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
