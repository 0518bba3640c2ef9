# The namespace, held to the Pod Security "restricted" profile: a pod that is not (root,
# privilege escalation, capabilities, no seccomp profile, host paths) is refused.
apiVersion: v1
kind: Namespace
metadata:
  name: escape
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
    pod-security.kubernetes.io/warn: restricted
    pod-security.kubernetes.io/audit: restricted
