# edge-a: the base's edge unit, renamed (Deployment and Service edge-a) and labelled
# app.kubernetes.io/instance=edge-a (selectors included), so that its Service reaches only its own pod.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../../base/edge
nameSuffix: -a
labels:
  - pairs:
      app.kubernetes.io/instance: edge-a
    includeSelectors: true
