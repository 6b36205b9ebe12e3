# segxfer: the grasp-database service (API, worker and, with the dask extra, Dask).
#
#   docker build -t segxfer .
#   docker run -p 8000:8000 segxfer            # SQLite in /data, in-process worker
#   docker compose up --scale worker=3         # Postgres + API + workers (docker-compose.yml)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# OpenMP runtime for wheels that link it without vendoring it.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app

# Only what the package needs (see .dockerignore); tests and benchmarks stay out.
# Installed with the lock (the exact versions the test suite last passed with).
# gcc builds the compiled clustering loop (segxfer/_agglomerate.c, see setup.py) and
# leaves again in the same layer. The check fails the build if the module did not
# compile (segxfer would still install, with the pure-Python loop, 6-9x slower); -P
# makes it import the installed package, not the ./segxfer sources in /app.
COPY pyproject.toml setup.py README.md constraints.txt ./
COPY segxfer ./segxfer
COPY segxferd ./segxferd
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install -c constraints.txt ".[dask]" \
    && python -P -c "import sys, segxfer.hierarchical as h; sys.exit(not h.compiled_available())" \
    && apt-get purge -y --auto-remove gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

# Run as an unprivileged user; the default SQLite database lives in /data.
RUN useradd --create-home --uid 10001 segxfer \
    && mkdir -p /data \
    && chown segxfer:segxfer /data
USER segxfer
WORKDIR /data
ENV SEGXFER_DATA_DIR=/data
VOLUME ["/data"]

EXPOSE 8000

# Liveness of the API (no curl in the slim image: Python's urllib). Services of the
# same image that serve no HTTP (worker, dask) switch this off in docker-compose.yml.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status != 200)"]

CMD ["segxfer", "serve", "--host", "0.0.0.0", "--port", "8000"]
