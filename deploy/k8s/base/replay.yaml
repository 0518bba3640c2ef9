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
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      terminationGracePeriodSeconds: 60
      containers:
        - name: replay
          image: escape
          args: [replay, --listen, "0.0.0.0:50051", --checkpoint, /data/replay/replay.ckpt, --metrics, "0.0.0.0:9101"]
          env:
            - {name: ESCAPE_CONFIG, value: /etc/escape/cluster.toml}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9101}
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data/replay}
            - {name: config, mountPath: /etc/escape, readOnly: true}
      volumes:
        - name: config
          configMap: {name: escape-config}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 4Gi}
