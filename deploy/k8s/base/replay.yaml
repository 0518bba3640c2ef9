# The replay: one pod with a stable address (headless Service: the actors' insert streams
# and the learner's sample streams are long-lived) and its snapshots on a volume claim.
apiVersion: v1
kind: Service
metadata:
  name: replay
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: replay}
  ports:
    - {name: grpc, port: 50051}
    - {name: metrics, port: 9101}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay
spec:
  serviceName: replay
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: replay}
  template:
    metadata:
      labels: {app.kubernetes.io/name: replay}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9101"}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60
      containers:
        - name: replay
          image: escape
          args: [replay, --listen, "0.0.0.0:50051", --checkpoint, /data/replay/replay.ckpt, --metrics, "0.0.0.0:9101"]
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
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9101}
          startupProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50051"]}
            periodSeconds: 5
            failureThreshold: 120
            timeoutSeconds: 4
          readinessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50051"]}
            periodSeconds: 5
            timeoutSeconds: 4
          livenessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50051"]}
            timeoutSeconds: 4
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data/replay}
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
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 4Gi}
