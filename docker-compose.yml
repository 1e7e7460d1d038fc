# ler-precoder with Redis: build workers (scalable), a one-shot precompute that hands them
# the builds, then the API (scalable) serves.
#   docker compose up --build                      # redis, 2 workers, precompute, 1 API replica
#   docker compose up --build --scale api=3        # 3 API replicas sharing Redis
#   docker compose up --build --scale worker=4     # 4 build workers
#   docker compose --profile load run --rm locust  # the headless load test against them
# The API replicas publish host ports 8000-8009 (one each); inside the compose network
# they are all "api:8000", which the locust service uses. Several workers on one host share
# its cores: add "--threads" (cores / workers) to the worker command there.

x-image: &image
  image: ler-precoder:latest
  build:
    context: .

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 2s
      timeout: 2s
      retries: 30

  worker:
    <<: *image
    command: ["python", "-m", "precompute", "worker", "--config", "config/paper.yaml", "--store", "redis://redis:6379/0"]
    restart: unless-stopped
    # SIGTERM lets the current build finish; past this grace the build goes back to the queue.
    stop_grace_period: 5m
    healthcheck:
      disable: true  # the image's HEALTHCHECK is the API's /healthz; a worker serves no HTTP
    deploy:
      replicas: 2
    depends_on:
      redis:
        condition: service_healthy

  precompute:
    <<: *image
    command: ["python", "-m", "precompute", "--config", "config/paper.yaml", "--store", "redis://redis:6379/0", "--distributed", "--wait-for-workers", "60"]
    restart: "no"
    depends_on:
      redis:
        condition: service_healthy
      worker:
        condition: service_started

  api:
    <<: *image
    command: ["python", "-m", "service", "--config", "config/paper.yaml", "--store", "redis://redis:6379/0", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
    restart: unless-stopped
    # The kernel moves a closed listener's queued connections to another of its group, so
    # the two workers listen on sockets of their own and share connections out
    # (docs/operations.md); a namespaced setting, the container's own.
    sysctls:
      net.ipv4.tcp_migrate_req: 1
    environment:
      PRECODER_API_KEYS: ${PRECODER_API_KEYS:-}
    ports:
      - "8000-8009:8000"
    depends_on:
      redis:
        condition: service_healthy
      precompute:
        condition: service_completed_successfully

  locust:
    image: locustio/locust:2.32.0
    profiles: ["load"]
    command: ["-f", "/mnt/loadtest/locustfile.py", "--headless", "-u", "20", "-r", "10", "-t", "20s", "--host", "http://api:8000"]
    environment:
      PRECODER_API_KEY: ${PRECODER_API_KEY:-}
    volumes:
      - ./loadtest:/mnt/loadtest:ro
    depends_on:
      api:
        condition: service_healthy

volumes:
  redis-data:
