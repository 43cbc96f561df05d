# One image for the API and the workers (the command picks the role), set up as the README does:
# torch==2.13.0 first (pip then keeps the CPU build unless the base image brings CUDA), then the project.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    NFICP_DATA_DIR=/data \
    ANNY_CACHE_DIR=/data/.anny_cache

WORKDIR /app
RUN pip install torch==2.13.0
COPY . /app
RUN pip install . && useradd --create-home --uid 1000 nficp && mkdir -p /data && chown nficp /data

USER nficp
VOLUME ["/data"]
EXPOSE 8000

# The API by default; compose runs `nficp worker` from the same image for the workers.
CMD ["nficp", "serve", "--host", "0.0.0.0", "--port", "8000"]
