# Pod Security Admission enforces the "restricted" profile here: a pod that runs as root, keeps a capability,
# may escalate privileges or has no seccomp profile is refused at admission, whatever a later edit says.
# The profile's version is pinned (not "latest") so that a cluster upgrade cannot change what is enforced.
apiVersion: v1
kind: Namespace
metadata:
  name: uavedge
  labels:
    app.kubernetes.io/name: uavedge
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: v1.31
    pod-security.kubernetes.io/warn: restricted
    pod-security.kubernetes.io/warn-version: v1.31
