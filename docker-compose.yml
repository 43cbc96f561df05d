# Redis (persistent) + API + a CPU worker; `docker compose --profile gpu up` adds a GPU worker.
# Scale CPU workers with `docker compose up --scale worker=4`. All of them share the data volume.
#
# The API is published on every interface, so it needs API keys:
#   NFICP_API_KEYS=key1,key2 docker compose up
# On a network you trust, it serves without keys only when told so explicitly (it logs a warning):
#   NFICP_API_KEYS= NFICP_ALLOW_UNAUTHENTICATED_PUBLIC=1 docker compose up
# With NFICP_API_KEYS unset, compose refuses to start; with it empty and no opt-in, the API refuses.
#
# Worker threads: each worker uses NFICP_THREADS cores (default 2); with --scale worker=N on a host of
# C cores, set NFICP_THREADS=C/N so the workers do not oversubscribe the cores.
x-nficp-env: &nficp-env
  REDIS_URL: redis://redis:6379/0
  NFICP_DATA_DIR: /data
  NFICP_LOG_LEVEL: INFO

x-worker-env: &worker-env
  <<: *nficp-env
  NFICP_THREADS: ${NFICP_THREADS:-2}
  OMP_NUM_THREADS: ${NFICP_THREADS:-2}

services:
  redis:
    image: redis:7-alpine
    # Redis is the system of record for jobs: it must refuse writes when full (the API answers 503), never
    # evict job records, leases or queued messages.
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec",
              "--maxmemory", "${NFICP_REDIS_MAXMEMORY:-1gb}", "--maxmemory-policy", "noeviction"]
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
      NFICP_API_KEYS: ${NFICP_API_KEYS?set NFICP_API_KEYS=key1,key2 (or NFICP_API_KEYS= with NFICP_ALLOW_UNAUTHENTICATED_PUBLIC=1 on a trusted network)}
      NFICP_ALLOW_UNAUTHENTICATED_PUBLIC: ${NFICP_ALLOW_UNAUTHENTICATED_PUBLIC:-0}
    ports:
      - "8000:8000"
    volumes:
      - nficp-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3
    restart: unless-stopped

  worker:
    image: nficp:latest
    command: ["nficp", "worker"]
    environment:
      <<: *worker-env
      NFICP_DEVICE: cpu
    volumes:
      - nficp-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      disable: true  # serves no HTTP; the API's /readyz and nficp_workers_ready count its heartbeats
    # `docker stop` sends SIGTERM (Celery's warm shutdown: the running job finishes), then SIGKILL after
    # this long: longer than a job may run (NFICP_TASK_TIME_LIMIT, 1800 s by default)
    stop_grace_period: 31m
    restart: unless-stopped

  worker-gpu:
    build:
      context: .
      args:
        TORCH_INDEX: https://pypi.org/simple  # PyPI's torch wheels for Linux are the CUDA build
    image: nficp:gpu
    profiles: ["gpu"]
    command: ["nficp", "worker"]
    environment:
      <<: *worker-env
      NFICP_DEVICE: cuda
    volumes:
      - nficp-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      disable: true
    stop_grace_period: 31m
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
