apiVersion: v1
kind: Service
metadata:
  name: sea-serve
  labels:
    app.kubernetes.io/name: sea-serve
spec:
  selector:
    app.kubernetes.io/name: sea-serve
  ports:
    - name: http
      port: 8080
      targetPort: http
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
