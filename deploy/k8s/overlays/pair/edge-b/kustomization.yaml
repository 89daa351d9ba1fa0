# edge-b: the base's edge unit, renamed (Deployment and Service edge-b) and labelled
# app.kubernetes.io/instance=edge-b (selectors included), so that its Service reaches only its own pod.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../../base/edge
nameSuffix: -b
labels:
  - pairs:
      app.kubernetes.io/instance: edge-b
    includeSelectors: true
