# The policy server for robots, behind a ClusterIP Service. It serves the shipped weights
# embedded in the binary; add `--checkpoint PATH` on a volume holding a learner's
# actor.weights (a ReadWriteMany claim, or a copy) to serve and hot-reload a run of your own.
apiVersion: v1
kind: Service
metadata:
  name: serve
spec:
  selector: {app.kubernetes.io/name: serve}
  ports:
    - {name: grpc, port: 50061}
    - {name: metrics, port: 9105}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: serve
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: serve}
  template:
    metadata:
      labels: {app.kubernetes.io/name: serve}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9105"}
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: serve
          image: escape
          args: [serve, --listen, "0.0.0.0:50061", --metrics, "0.0.0.0:9105"]
          env:
            - {name: ESCAPE_CONFIG, value: /etc/escape/cluster.toml}
          ports:
            - {name: grpc, containerPort: 50061}
            - {name: metrics, containerPort: 9105}
          readinessProbe:
            grpc: {port: 50061}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50061}
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {cpu: "2", memory: 1Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/escape, readOnly: true}
      volumes:
        - name: config
          configMap: {name: escape-config}
