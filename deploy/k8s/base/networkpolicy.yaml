# Who may reach what. Nothing reaches a pod of the namespace but what a rule below lets in:
# the replay's gRPC port only from the actors and the learner (which of Insert, Sample and
# Checkpoint a client may call is the token's scope: an actor's token inserts, only the
# learner's samples and checkpoints); the learner's and the actors' from the namespace; the
# policy server's from anywhere (robots); the metrics ports from any namespace (Prometheus).
# Egress is left open (DNS, and the clients' own connections).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: default-deny-ingress
spec:
  podSelector: {}
  policyTypes: [Ingress]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: replay
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: replay}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: actor}
        - podSelector:
            matchLabels: {app.kubernetes.io/name: learner}
      ports:
        - {protocol: TCP, port: 50051}
    - from:
        - namespaceSelector: {}
      ports:
        - {protocol: TCP, port: 9101}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: learner
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: learner}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector: {}
      ports:
        - {protocol: TCP, port: 50052}
    - from:
        - namespaceSelector: {}
      ports:
        - {protocol: TCP, port: 9102}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: actor
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: actor}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector: {}
      ports:
        - {protocol: TCP, port: 50053}
    - from:
        - namespaceSelector: {}
      ports:
        - {protocol: TCP, port: 9103}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: evaluator
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: evaluator}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector: {}
      ports:
        - {protocol: TCP, port: 50054}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: serve
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: serve}
  policyTypes: [Ingress]
  ingress:
    - ports:
        - {protocol: TCP, port: 50061}
    - from:
        - namespaceSelector: {}
      ports:
        - {protocol: TCP, port: 9105}
