# The coordinator: one process (the single writer of its store), as a
# StatefulSet of one with a persistent volume for the store, behind a
# Service with its REST (http) and gRPC ports.
apiVersion: v1
kind: Service
metadata:
  name: farm-coordinator
  labels:
    app.kubernetes.io/name: render-farm
    app.kubernetes.io/component: coordinator
spec:
  selector:
    app.kubernetes.io/name: render-farm
    app.kubernetes.io/component: coordinator
  ports:
    - name: http
      port: 8080
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
---
# The StatefulSet's governing Service (stable pod DNS name).
apiVersion: v1
kind: Service
metadata:
  name: farm-coordinator-headless
  labels:
    app.kubernetes.io/name: render-farm
    app.kubernetes.io/component: coordinator
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: render-farm
    app.kubernetes.io/component: coordinator
  ports:
    - name: http
      port: 8080
      targetPort: http
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: farm-coordinator
  labels:
    app.kubernetes.io/name: render-farm
    app.kubernetes.io/component: coordinator
spec:
  serviceName: farm-coordinator-headless
  # Never more than one: the coordinator is the only writer of its store.
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: render-farm
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: render-farm
        app.kubernetes.io/component: coordinator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      # Workers give back their leases on SIGTERM; the store is committed
      # per result, so a short grace period loses nothing.
      terminationGracePeriodSeconds: 30
      containers:
        - name: coordinator
          image: render-farm:0.1.0
          command: ["coordinator"]
          args: ["--log-format", "json"]
          env:
            - name: FARM_HTTP
              value: 0.0.0.0:8080
            - name: FARM_GRPC
              value: 0.0.0.0:50051
            - name: FARM_DATA_DIR
              value: /var/lib/farm
            - name: FARM_TOKENS_FILE
              value: /etc/farm/tokens
            - name: FARM_WORKER_TOKEN
              valueFrom:
                secretKeyRef:
                  name: farm-tokens
                  key: worker-token
            - name: FARM_SUBMIT_RATE
              value: "5"
          ports:
            - name: http
              containerPort: 8080
            - name: grpc
              containerPort: 50051
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
          # Loading a large store takes a while; do not kill it meanwhile.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 150
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
          volumeMounts:
            - name: data
              mountPath: /var/lib/farm
            - name: tokens
              mountPath: /etc/farm/tokens
              subPath: tokens
              readOnly: true
      volumes:
        - name: tokens
          secret:
            secretName: farm-tokens
            items:
              - key: tokens
                path: tokens
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
