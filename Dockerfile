# The occupancy HTTP service, CPU only.
#   docker build -t workspace-occupancy .   (or: podman build ...)
#   docker run -p 8000:8000 workspace-occupancy
# Settings come from OCCUPANCY_* variables (see service/settings.py), e.g. -e OCCUPANCY_API_KEY=... ;
# it serves the shipped model, installed with the package (occupancy/models/default); serve another model folder with
# -v /path/model:/model:ro -e OCCUPANCY_MODEL_DIR=/model (it is verified at start).
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# CPU-only torch; a torch 2.13.0 already in the base image satisfies the pin and nothing is downloaded.
RUN python -m pip install "torch==2.13.0" --extra-index-url https://download.pytorch.org/whl/cpu

WORKDIR /app
# Dependencies first (cached while only the code changes): the project's metadata with empty packages.
COPY pyproject.toml ./
RUN for d in occupancy occupancy/model occupancy/sim service export cli clients/python/src/occupancy_client; do \
        mkdir -p $d && touch $d/__init__.py; done \
    && python -m pip install ".[service]" \
    && python -m pip uninstall -y workspace-occupancy \
    && rm -rf occupancy service export cli clients build *.egg-info

# The code with the shipped model (package data of occupancy), installed; the sources go afterwards, so that the
# image serves the installed package as a wheel install would.
COPY occupancy ./occupancy
COPY service ./service
COPY export ./export
COPY cli ./cli
COPY clients/python/src/occupancy_client ./clients/python/src/occupancy_client
RUN python -m pip install --no-deps . && rm -rf build *.egg-info occupancy service export cli clients

# The engine's compiled loops (numba) compiled once here into a cache the server reads at start (and rewrites on a
# CPU of another kind): it loads in about 1 s instead of 8.
ENV NUMBA_CACHE_DIR=/app/numba-cache
RUN python -c "from occupancy.engine import OccupancyEngine; OccupancyEngine()"

RUN useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin occupancy \
    && chown -R 10001 /app/numba-cache
USER 10001

ENV OCCUPANCY_HOST=0.0.0.0 \
    OCCUPANCY_PORT=8000
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
CMD ["occupancy", "serve", "--host", "0.0.0.0", "--port", "8000"]
