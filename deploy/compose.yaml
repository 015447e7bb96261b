# A farm on one Docker host: the coordinator with its store on a volume, and
# a worker service to scale:
#
#   cd deploy
#   printf 'studio:%s\n' "$(openssl rand -hex 24)" > tokens.txt
#   export FARM_WORKER_TOKEN=$(openssl rand -hex 24)
#   docker compose up --build --scale worker=4
#
# Workers reach the coordinator by its service name; only the REST port is
# published on the host.
name: render-farm

services:
  coordinator:
    image: render-farm:0.1.0
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    command: ["coordinator"]
    environment:
      FARM_HTTP: 0.0.0.0:8080
      FARM_GRPC: 0.0.0.0:50051
      FARM_DATA_DIR: /var/lib/farm
      FARM_TOKENS_FILE: /run/secrets/farm_tokens
      FARM_WORKER_TOKEN: ${FARM_WORKER_TOKEN:?export FARM_WORKER_TOKEN first}
      FARM_LOG_FORMAT: json
    ports:
      - "8080:8080"
    volumes:
      - farm-data:/var/lib/farm
    secrets:
      - farm_tokens
    restart: unless-stopped
    healthcheck:
      # The image has no curl: bash's /dev/tcp asks /readyz.
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /readyz HTTP/1.0\\r\\n\\r\\n' >&3 && grep -q '200 OK' <&3"]
      interval: 5s
      timeout: 3s
      retries: 10

  worker:
    image: render-farm:0.1.0
    command: ["worker"]
    environment:
      FARM_COORDINATOR: http://coordinator:50051
      FARM_WORKER_TOKEN: ${FARM_WORKER_TOKEN:?export FARM_WORKER_TOKEN first}
      FARM_LOG_FORMAT: json
    depends_on:
      coordinator:
        condition: service_healthy
    restart: unless-stopped

volumes:
  farm-data: {}

secrets:
  farm_tokens:
    file: ./tokens.txt
