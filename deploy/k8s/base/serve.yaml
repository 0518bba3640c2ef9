# The policy server for robots, behind a ClusterIP Service. It serves the shipped weights
# embedded in the binary and never a learner's: to serve what the evaluator's promotion
# gate promoted, put the gate folder on a ReadWriteMany claim mounted by both and add
# `--promoted /data/logs/gate` here (docs/DISTRIBUTED.md, "The promotion gate"). Never
# `--checkpoint` on the learner's actor.weights: that serves weights nobody evaluated.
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
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      automountServiceAccountToken: false
      containers:
        - name: serve
          image: escape
          args: [serve, --listen, "0.0.0.0:50061", --metrics, "0.0.0.0:9105"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          env:
            - {name: ESCAPE_CONFIG, value: /etc/escape/cluster.toml}
            - {name: ESCAPE_TLS_CERT, value: /var/run/escape/tls/server.pem}
            - {name: ESCAPE_TLS_KEY, value: /var/run/escape/tls/server-key.pem}
            - {name: ESCAPE_TLS_CA, value: /var/run/escape/tls/ca.pem}
            - {name: ESCAPE_TLS_CLIENT_CA, value: /var/run/escape/tls/ca.pem}
            - {name: ESCAPE_TOKEN_FILE, value: /var/run/escape/token/token}
          ports:
            - {name: grpc, containerPort: 50061}
            - {name: metrics, containerPort: 9105}
          readinessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50061"]}
            periodSeconds: 5
            timeoutSeconds: 4
          livenessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50061"]}
            timeoutSeconds: 4
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {cpu: "2", memory: 1Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/escape, readOnly: true}
            - {name: tls, mountPath: /var/run/escape/tls, readOnly: true}
            - {name: token, mountPath: /var/run/escape/token, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: config
          configMap: {name: escape-config}
        - name: tls
          secret: {secretName: escape-tls, defaultMode: 0440}
        - name: token
          secret: {secretName: escape-token, defaultMode: 0440}
        - name: tmp
          emptyDir: {sizeLimit: 64Mi}
---
# At least one policy server stays up while nodes are drained (robots keep their answers).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: serve
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: serve}
