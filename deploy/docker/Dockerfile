# The furnace-wall service: one image for the CLI, Dask workers and the tile server.
FROM python:3.11.7-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/home/furnace/.cache/numba \
    NUMBA_NUM_THREADS=1 \
    ZARR_THREADING__MAX_WORKERS=1

RUN groupadd --gid 10001 furnace && useradd --uid 10001 --gid furnace --create-home furnace

WORKDIR /opt/furnace
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY tasks ./tasks
COPY storage ./storage
COPY deploy/dask/furnace.yaml /etc/dask/furnace.yaml
RUN pip install --no-cache-dir ".[serve,readers,s3]"

USER furnace
WORKDIR /home/furnace
EXPOSE 8000 8786 8787
ENTRYPOINT ["furnace"]
CMD ["--help"]
