# Workers: stateless, as many as the queue needs. Each one uses all the
# cores it is given; the requests below are what the scheduler reserves.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: farm-worker
  labels:
    app.kubernetes.io/name: render-farm
    app.kubernetes.io/component: worker
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: render-farm
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: render-farm
        app.kubernetes.io/component: worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      # A worker abandons its task on SIGTERM and reports it; the task goes
      # straight back to the queue.
      terminationGracePeriodSeconds: 15
      containers:
        - name: worker
          image: render-farm:0.1.0
          command: ["worker"]
          args: ["--threads", "4", "--log-format", "json"]
          env:
            - name: FARM_COORDINATOR
              value: http://farm-coordinator:50051
            - name: FARM_WORKER_TOKEN
              valueFrom:
                secretKeyRef:
                  name: farm-tokens
                  key: worker-token
            # The pod name, shown in GET /api/v1/workers and the metrics.
            - name: FARM_WORKER_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          resources:
            requests:
              cpu: "4"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
