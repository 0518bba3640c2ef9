# The actors: a Deployment to scale (kubectl -n escape scale deployment/actor --replicas=N);
# each pod takes its id (its seeds) from its host name.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: actor}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9103"}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      containers:
        - name: actor
          image: escape
          args: [actor, --method, ppo, --replay, "replay-0.replay:50051", --learner, "learner-0.learner:50052", --id-from-host, --listen, "0.0.0.0:50053", --metrics, "0.0.0.0:9103", --scene-cache, /cache/scenes]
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
            - {name: ESCAPE_TOKEN_FILE, value: /var/run/escape/token/actor-token}
          ports:
            - {name: grpc, containerPort: 50053}
            - {name: metrics, containerPort: 9103}
          readinessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50053"]}
            periodSeconds: 5
            timeoutSeconds: 4
          livenessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50053"]}
            timeoutSeconds: 4
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/escape, readOnly: true}
            - {name: tls, mountPath: /var/run/escape/tls, readOnly: true}
            - {name: token, mountPath: /var/run/escape/token, readOnly: true}
            - {name: tmp, mountPath: /tmp}
            # The training scenes, made once per pod and read back when its container
            # restarts (a minute saved each time).
            - {name: scenes, mountPath: /cache}
      volumes:
        - name: config
          configMap: {name: escape-config}
        - name: tls
          secret: {secretName: escape-tls, defaultMode: 0440}
        - name: token
          secret: {secretName: escape-actor-token, defaultMode: 0440}
        - name: tmp
          emptyDir: {sizeLimit: 64Mi}
        - name: scenes
          emptyDir: {sizeLimit: 512Mi}
