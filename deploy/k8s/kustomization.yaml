# kubectl apply -k deploy/k8s
# The bearer token is optional: kubectl create secret generic orbitgrasp --from-literal=token=...
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
