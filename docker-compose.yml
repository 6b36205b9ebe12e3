# segxfer on Postgres with separate API and worker containers.
#
# Two secrets come from the environment (or a .env file beside this one), never
# from this file: POSTGRES_PASSWORD (URL-safe characters, e.g. `openssl rand -hex 24`)
# and SEGXFER_BOOTSTRAP_KEY, the first API key, created as an admin key (stored
# hashed) when the database has none; without it the API refuses to start. Make one
# with `docker compose run --rm --no-deps api segxfer keys generate` (or `segxfer keys
# generate` wherever segxfer is installed).
#
#   docker compose up --build                    # postgres, api (:8000), one worker
#   docker compose up --scale worker=3           # three workers claiming jobs
#   SEGXFER_DASK_SCHEDULER=tcp://scheduler:8786 \
#     docker compose --profile dask up --scale dask-worker=4
#                                                # fan-out inside jobs on a Dask cluster
#
# The API runs the migrations on start; the workers start once it reports ready
# (/readyz: database reachable, schema at head). Without the dask profile leave
# SEGXFER_DASK_SCHEDULER unset: workers then fan out on local processes.

x-segxfer: &segxfer
  build: .
  image: segxfer:latest
  restart: unless-stopped

x-database: &database
  SEGXFER_DATABASE_URL: "postgresql+psycopg://segxfer:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (see the top of docker-compose.yml)}@postgres:5432/segxfer"

services:
  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: segxfer
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (see the top of docker-compose.yml)}
      POSTGRES_DB: segxfer
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U segxfer -d segxfer"]
      interval: 5s
      timeout: 5s
      retries: 20

  api:
    <<: *segxfer
    command: ["segxfer", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
    environment:
      <<: *database
      # the API refuses to listen on 0.0.0.0 without a key (segxfer serve)
      SEGXFER_BOOTSTRAP_KEY: ${SEGXFER_BOOTSTRAP_KEY:-}
      SEGXFER_ALLOWED_ORIGINS: ${SEGXFER_ALLOWED_ORIGINS:-}
    ports:
      - "8000:8000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status != 200)"
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 6

  worker:
    <<: *segxfer
    command: ["segxfer", "worker"]
    environment:
      <<: *database
      # empty = local processes; set it (see the top) together with --profile dask
      SEGXFER_DASK_SCHEDULER: ${SEGXFER_DASK_SCHEDULER:-}
      SEGXFER_N_JOBS: ${SEGXFER_N_JOBS:-1}
    depends_on:
      api:
        condition: service_healthy
    # SIGTERM lets the current job finish; a job cut off by SIGKILL is claimed again
    # by another worker once its lease lapses.
    stop_grace_period: 5m
    healthcheck:
      disable: true

  scheduler:
    <<: *segxfer
    profiles: [dask]
    command: ["dask", "scheduler", "--port", "8786", "--dashboard-address", ":8787"]
    ports:
      - "8787:8787"
    healthcheck:
      disable: true

  dask-worker:
    <<: *segxfer
    profiles: [dask]
    command: ["dask", "worker", "tcp://scheduler:8786"]
    depends_on:
      - scheduler
    healthcheck:
      disable: true

volumes:
  pgdata:
