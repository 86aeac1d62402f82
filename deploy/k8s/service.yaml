apiVersion: v1
kind: Service
metadata:
  name: orbitgrasp
  labels:
    app.kubernetes.io/name: orbitgrasp
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: orbitgrasp
  ports:
    - name: http
      port: 8000
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
