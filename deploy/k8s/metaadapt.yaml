# metaadapt-server on Kubernetes: a StatefulSet (one SQLite database per
# replica, on its own volume), probes on grpc.health.v1, a headless Service
# that names each replica, and a Service for clients.
#
# One replica holds one database: replicas do not share or replicate data.
# To serve more robots or tasks than one server takes, shard by task: give
# each replica its own set of tasks and route by task in an L7 gRPC proxy
# (docs/operations.md: "Sharding by task"). The TLS certificate comes from the secret
# metaadapt-tls (server.pem, server.key).
apiVersion: v1
kind: Service
metadata:
  name: metaadapt
  labels: {app: metaadapt}
spec:
  clusterIP: None  # headless: metaadapt-0.metaadapt, metaadapt-1.metaadapt, ...
  selector: {app: metaadapt}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9464, targetPort: metrics}
---
apiVersion: v1
kind: Service
metadata:
  name: metaadapt-grpc
  labels: {app: metaadapt}
spec:
  selector: {app: metaadapt}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: metaadapt
spec:
  serviceName: metaadapt
  replicas: 1
  selector:
    matchLabels: {app: metaadapt}
  template:
    metadata:
      labels: {app: metaadapt}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      terminationGracePeriodSeconds: 60
      containers:
        - name: server
          image: metaadapt-server:latest
          args:
            - --listen=0.0.0.0:50051
            - --db=/var/lib/metaadapt/metaadapt.db
            - --tls_cert=/etc/metaadapt/server.pem
            - --tls_key=/etc/metaadapt/server.key
            - --backup_dir=/var/lib/metaadapt/backups
            - --metrics_listen=0.0.0.0:9464
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9464}
          # Kubernetes' gRPC probes call grpc.health.v1.Health/Check, which
          # the server answers without a token; NOT_SERVING once it drains.
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 16Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: data, mountPath: /var/lib/metaadapt}
            - {name: tls, mountPath: /etc/metaadapt, readOnly: true}
      volumes:
        - name: tls
          secret: {secretName: metaadapt-tls}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 100Gi}
