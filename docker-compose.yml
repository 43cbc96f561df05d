# Redis (persistent) + API + a CPU worker; `docker compose --profile gpu up` adds a GPU worker.
# Scale CPU workers with `docker compose up --scale worker=4`. All of them share the data volume.
x-nficp-env: &nficp-env
  REDIS_URL: redis://redis:6379/0
  NFICP_DATA_DIR: /data
  NFICP_LOG_LEVEL: INFO

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: .
    image: nficp:latest
    # REDIS_URL is set, so `nficp serve` uses it: no embedded broker. Its bundled worker stays off here
    # (NFICP_SERVE_WORKERS=0); the worker services below do the work.
    command: ["nficp", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *nficp-env
      NFICP_SERVE_WORKERS: "0"
      NFICP_API_KEYS: ${NFICP_API_KEYS:-}
    ports:
      - "8000:8000"
    volumes:
      - nficp-data:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    image: nficp:latest
    command: ["nficp", "worker"]
    environment:
      <<: *nficp-env
      NFICP_DEVICE: cpu
    volumes:
      - nficp-data:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker-gpu:
    image: nficp:latest
    profiles: ["gpu"]
    command: ["nficp", "worker"]
    environment:
      <<: *nficp-env
      NFICP_DEVICE: cuda
    volumes:
      - nficp-data:/data
    depends_on:
      redis:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    restart: unless-stopped

volumes:
  redis-data:
  nficp-data:
