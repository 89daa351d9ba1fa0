# Shared by every edge in the namespace (they select app.kubernetes.io/component=edge, not an instance):
# the NetworkPolicy that admits only the UAVs' UDP port and the PodDisruptionBudget.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - networkpolicy.yaml
  - poddisruptionbudget.yaml
