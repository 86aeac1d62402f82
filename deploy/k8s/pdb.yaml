apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: orbitgrasp
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: orbitgrasp
