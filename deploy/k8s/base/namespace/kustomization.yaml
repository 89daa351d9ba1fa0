# The namespace alone, so that it can be applied before the key Secret is created in it:
#   kubectl apply -k deploy/k8s/base/namespace
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
