# The furnace-wall service: one image for the CLI, Dask workers and the tile server.
#   docker build -f deploy/docker/Dockerfile -t furnace-wall:0.1.0 .
FROM python:3.11.7-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/home/furnace/.cache/numba \
    NUMBA_NUM_THREADS=1 \
    ZARR_THREADING__MAX_WORKERS=1

RUN groupadd --gid 10001 furnace && useradd --uid 10001 --gid furnace --create-home furnace

WORKDIR /opt/furnace
COPY pyproject.toml README.md ./
COPY deploy/constraints.txt ./deploy/constraints.txt
COPY pipeline ./pipeline
COPY tasks ./tasks
COPY storage ./storage
COPY deploy/dask/furnace.yaml /etc/dask/furnace.yaml
# every dependency at the version the tests passed with (deploy/constraints.txt)
RUN pip install --no-cache-dir -c deploy/constraints.txt ".[serve,readers,s3]"

# the mount points of the stores and job files, owned by the service's user: a named volume
# mounted on /srv/stores starts as a copy of this folder, so the non-root workers can write it
RUN mkdir -p /srv/stores /srv/jobs && chown furnace:furnace /srv/stores

USER furnace
WORKDIR /home/furnace
EXPOSE 8000 8786 8787
# the tile server's health endpoint (`furnace serve`); the compose file and the Kubernetes
# manifests give the scheduler and workers probes of their own
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
ENTRYPOINT ["furnace"]
CMD ["--help"]
