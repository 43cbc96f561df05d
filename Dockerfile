# One image for the API and the workers (the command picks the role), set up as the README does:
# torch==2.13.0 first, then the project (`pip install .`), which then keeps the torch already there.
# TORCH_INDEX picks the torch build: the CPU one by default (the API and CPU workers; a fraction of the
# CUDA build's size), the CUDA one from PyPI's default index for GPU workers:
#   docker build -t nficp:latest .
#   docker build -t nficp:gpu --build-arg TORCH_INDEX=https://pypi.org/simple .   (compose's gpu profile)
FROM python:3.11-slim

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NFICP_DATA_DIR=/data \
    ANNY_CACHE_DIR=/data/.anny_cache

WORKDIR /app
RUN pip install torch==2.13.0 --index-url "${TORCH_INDEX}"
# .dockerignore keeps .git, .venv, runs/, data/ and caches out of the build context
COPY . /app
RUN pip install . && useradd --create-home --uid 1000 nficp && mkdir -p /data && chown nficp /data

USER nficp
VOLUME ["/data"]
EXPOSE 8000

# The API's liveness (the default command). Worker containers run `nficp worker`, which serves no HTTP:
# compose turns this check off for them (their liveness is their heartbeat, counted by the API's /readyz).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

# The API by default; compose runs `nficp worker` from the same image for the workers.
# Without API keys, `nficp serve` refuses to listen on 0.0.0.0 unless NFICP_ALLOW_UNAUTHENTICATED_PUBLIC=1.
CMD ["nficp", "serve", "--host", "0.0.0.0", "--port", "8000"]
