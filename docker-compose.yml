# Redis, several stateless API replicas behind nginx, and job workers. Every replica reads and
# writes scenes in the one Redis, so any replica answers for any scene; the API replicas only
# queue registrations and per-scene learning there, `reloc worker` processes run them.
#   RELOC_ADMIN_TOKEN=... docker compose up --build --scale api=3 --scale worker=2
#   curl http://127.0.0.1:8000/readyz

# What the API and the workers must agree on: the store and queue, and the methods a
# registration prepares (RELOC_METHODS, RELOC_PRESET, RELOC_PLUGINS; empty: the defaults).
x-reloc-env: &reloc-env
  RELOC_STORE: redis
  RELOC_REDIS_URL: redis://redis:6379/0
  RELOC_METHODS: ${RELOC_METHODS:-}
  RELOC_PRESET: ${RELOC_PRESET:-}
  RELOC_PLUGINS: ${RELOC_PLUGINS:-}

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: .
    image: reloc:latest
    environment:
      <<: *reloc-env
      RELOC_WORKERS: "2"
      # below nginx's proxy_read_timeout (120 s): a PUT that waits longer answers 202 and its job
      RELOC_REGISTER_WAIT_S: "90"
      RELOC_ADMIN_TOKEN: ${RELOC_ADMIN_TOKEN:-}
      RELOC_API_KEYS: ${RELOC_API_KEYS:-}
      RELOC_SAMPLE_SCENE: "true"
    depends_on:
      redis:
        condition: service_healthy
    deploy:
      replicas: 2
      resources:
        limits:
          memory: 4g
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3).status == 200 else 1)"]
      interval: 10s
      timeout: 3s
      start_period: 90s
      retries: 3
    stop_grace_period: 30s
    read_only: true
    tmpfs: ["/tmp"]
    security_opt: ["no-new-privileges:true"]
    restart: unless-stopped

  # Takes registration and learning jobs from the queue in Redis, one at a time, in a forked work
  # horse at nice 10. It serves no HTTP: its health check is that Redis answers (the image's own
  # checks /readyz). SIGTERM lets the running job finish within stop_grace_period; a job killed
  # past it is retried by another worker once its heartbeat expires.
  worker:
    image: reloc:latest
    command: ["reloc", "worker"]
    environment:
      <<: *reloc-env
    depends_on:
      redis:
        condition: service_healthy
    deploy:
      # two: a registration does not wait behind another scene's learning
      replicas: 2
      resources:
        limits:
          memory: 2g
    # a CPU weight below the API's (1024): nice orders threads within one container only, and
    # this keeps a registration from taking cores from localisations on a shared host
    cpu_shares: 256
    healthcheck:
      test: ["CMD", "python", "-c", "import redis,os; redis.Redis.from_url(os.environ['RELOC_REDIS_URL']).ping()"]
      interval: 10s
      timeout: 3s
      start_period: 30s
      retries: 3
    stop_grace_period: 120s
    # an init as PID 1 forwards SIGTERM to the worker and reaps its work horses
    init: true
    read_only: true
    tmpfs: ["/tmp"]
    security_opt: ["no-new-privileges:true"]
    restart: unless-stopped

  lb:
    image: nginx:1.28-alpine
    volumes: ["./deploy/nginx.conf:/etc/nginx/nginx.conf:ro"]
    ports: ["127.0.0.1:8000:8000"]
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3
    restart: unless-stopped

volumes:
  redis-data:
