# The farm's tokens. Replace both values before applying (see README.md):
# `tokens` is the coordinator's tokens file, one `tenant:token` a line;
# `worker-token` is what every worker presents over gRPC.
apiVersion: v1
kind: Secret
metadata:
  name: farm-tokens
  labels:
    app.kubernetes.io/name: render-farm
type: Opaque
stringData:
  tokens: |
    studio:replace-me-with-a-long-random-token
  worker-token: replace-me-with-another-long-random-token
