# One edge instance: Deployment "edge" and its UDP Service "edge". The pair overlay uses it twice, with the
# suffixes -a and -b and the instance labels edge-a and edge-b (which also go into the selectors).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
labels:
  - pairs:
      app.kubernetes.io/instance: edge
    includeSelectors: true
