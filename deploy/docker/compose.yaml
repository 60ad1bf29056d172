# A small cluster on one host: a Dask scheduler, two workers, the tile server and an S3-compatible
# object store (MinIO) holding the scans. The stores go to the `stores` volume, which the workers
# and the batch driver write and the tile server reads; the job files are read-only.
#   docker compose -f deploy/docker/compose.yaml up -d objects scheduler worker
#   (upload the scans to s3://furnaces/bf2/scans/, see README.md)
#   docker compose -f deploy/docker/compose.yaml run --rm cli       # furnace batch: stores + summary
#   docker compose -f deploy/docker/compose.yaml up -d tiles        # http://localhost:8000/
name: furnace

x-image: &image
  image: furnace-wall:0.1.0
  build:
    context: ../..
    dockerfile: deploy/docker/Dockerfile

x-s3-env: &s3env
  AWS_ENDPOINT_URL: http://objects:9000
  AWS_ACCESS_KEY_ID: furnace
  AWS_SECRET_ACCESS_KEY: furnace-secret
  AWS_DEFAULT_REGION: us-east-1

services:
  objects:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: furnace
      MINIO_ROOT_PASSWORD: furnace-secret
    volumes: ["objects:/data"]
    ports: ["9000:9000"]
    restart: unless-stopped

  scheduler:
    <<: *image
    entrypoint: ["dask", "scheduler"]
    command: ["--port", "8786", "--dashboard-address", ":8787"]
    ports: ["8786:8786", "8787:8787"]
    healthcheck:  # the scheduler's own HTTP health route, in place of the image's tile server check
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8787/health', timeout=4)"]
      interval: 30s
      timeout: 5s
      retries: 3
    restart: unless-stopped

  worker:
    <<: *image
    entrypoint: ["dask", "worker"]
    # a task writes its chunks of a store on /srv/stores, so the workers mount it writable
    command: ["tcp://scheduler:8786", "--nthreads", "1", "--memory-limit", "4GiB",
              "--local-directory", "/tmp/dask-worker"]
    environment: *s3env
    volumes: ["stores:/srv/stores"]
    deploy:
      replicas: 2
    depends_on: [scheduler]
    healthcheck:
      disable: true  # the scheduler watches its workers; they serve no tiles
    restart: unless-stopped

  tiles:
    <<: *image
    # the stores the batch wrote (start it after the first batch: it opens them at start-up)
    command: ["serve", "/srv/stores/bf2.zarr", "--host", "0.0.0.0", "--port", "8000"]
    volumes: ["stores:/srv/stores:ro"]
    ports: ["8000:8000"]
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 30s
      timeout: 5s
      start_period: 20s
      retries: 3
    restart: unless-stopped

  cli:
    <<: *image
    profiles: ["cli"]
    environment:
      <<: *s3env
      DASK_SCHEDULER_ADDRESS: tcp://scheduler:8786
    # the manifest's summary and the jobs' stores are on the stores volume; /srv/jobs is read-only
    command: ["batch", "/srv/jobs/manifest.toml"]
    volumes: ["stores:/srv/stores", "./jobs:/srv/jobs:ro"]
    depends_on: [scheduler, worker, objects]
    healthcheck:
      disable: true

volumes:
  objects:
  stores:
