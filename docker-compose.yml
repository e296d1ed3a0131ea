# Redis + several stateless API replicas behind nginx. Every replica reads and writes scenes
# in the one Redis, so any replica answers for any scene.
#   RELOC_ADMIN_TOKEN=... docker compose up --build --scale api=3
#   curl http://127.0.0.1:8000/readyz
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
      RELOC_STORE: redis
      RELOC_REDIS_URL: redis://redis:6379/0
      RELOC_WORKERS: "2"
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
