# ler-precoder: one image for the precompute job and the HTTP service.
#   docker build -t ler-precoder .
#   docker run --rm -p 8000:8000 ler-precoder   (serves config/paper.yaml from /data/store)
# Multi-stage: the build stage installs the package into a virtualenv; the runtime stage
# copies only that virtualenv and the configuration, and runs as a non-root user.

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY nearfield ./nearfield
COPY precoder ./precoder
COPY precompute ./precompute
COPY service ./service
RUN pip install --no-cache-dir .

FROM python:3.11-slim AS runtime
RUN groupadd --gid 10001 precoder \
    && useradd --create-home --uid 10001 --gid 10001 --shell /usr/sbin/nologin precoder \
    && mkdir -p /data \
    && chown precoder:precoder /data
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY config ./config
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PRECODER_CONFIG=/app/config/paper.yaml \
    PRECODER_STORE=/data/store
USER 10001:10001
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
