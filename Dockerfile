# The relocalisation API (runtime only: no torch). Build: docker build -t reloc .

# the /ui page's JavaScript (three.js), pinned by its lock file, from the npm registry
FROM node:20-slim AS ui
WORKDIR /ui
COPY service/ui/package.json service/ui/package-lock.json ./
RUN npm ci --no-audit --no-fund --loglevel=error

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 libusb-1.0-0 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# Dependencies first, so code edits do not reinstall them.
COPY pyproject.toml ./
RUN python - <<'PY' > /tmp/requirements.txt
import tomllib
print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))
PY
RUN pip install -r /tmp/requirements.txt

# the runtime only: tools/ (evaluation, benchmarks) and the training code's dependencies stay out
COPY core ./core
COPY methods ./methods
COPY service ./service
COPY scenes ./scenes
COPY models ./models
COPY openapi ./openapi
COPY --from=ui /ui/node_modules ./service/ui/node_modules
RUN pip install --no-deps . \
 && useradd --system --uid 10001 --no-create-home --home-dir /app reloc \
 && chown -R root:root /app && chmod -R a+rX /app

USER 10001:10001
ENV RELOC_HOST=0.0.0.0 \
    RELOC_PORT=8000 \
    RELOC_MODELS_DIR=/app/models
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3).status == 200 else 1)"
STOPSIGNAL SIGTERM
CMD ["reloc", "serve"]
