# syntax=docker/dockerfile:1
# corsair service image: the runtime only (no torch, no compilers), the demo catalog baked in.
# Build from the repository root:  docker build -f docker/Dockerfile -t corsair .
# (docker/compose.yaml does this; docker/Dockerfile.dockerignore keeps .venv and .cache out.)

# --- viewer: the web page (viewer/), type-checked and bundled; Node stays in this stage ---------
FROM node:20-bookworm-slim AS viewer
WORKDIR /src/viewer
COPY viewer/package.json viewer/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY viewer ./
# Writes ../service/api/static/ (index.html, app.js, style.css), the service's package data.
RUN npm run check && npm run build

# --- build: wheels of the project and of every runtime dependency ----------------------------
FROM python:3.11-slim-bookworm AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# Dependencies first, so this layer is rebuilt only when pyproject.toml changes. Every runtime
# dependency ships binary wheels for CPython 3.11 on Linux: no compiler is needed here either.
COPY pyproject.toml README.md ./
RUN mkdir service index model \
    && pip wheel --wheel-dir /wheels . \
    && rm /wheels/corsair-*.whl
COPY service service
COPY --from=viewer /src/service/api/static service/api/static
COPY index index
# model/ includes model/artifacts/, the shipped per-category encoders (<category>.onnx and its
# manifest): the wheel carries them as package data (pyproject.toml), and the service serves
# each category with its own from site-packages/model/artifacts/ (FeatureSettings.models).
COPY model model
RUN pip wheel --no-deps --wheel-dir /wheels . \
    && if ls /wheels | grep -iE '^(torch|nvidia)'; then echo "torch in the runtime" >&2; exit 1; fi

# --- runtime: Open3D's system libraries and the wheels, nothing else ---------------------------
# Both stages on Debian 12 (bookworm), pinned: the system libraries below were checked against
# what the wheels' native code links to on that release (docker/README.md).
FROM python:3.11-slim-bookworm AS runtime
# Open3D's Linux wheel needs these at import time.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-cache-dir --no-index --find-links=/wheels corsair \
    && python -c "import importlib.util as u, sys; sys.exit(u.find_spec('torch') is not None)"
# The viewer's page reached the image (service/api/routes/viewer.py serves it at /viewer/).
RUN python -c "import service.api.routes.viewer as v; assert (v.STATIC_DIR / 'index.html').is_file(), v.STATIC_DIR"
# Every encoder of the build context reached the image, where the service looks for them.
RUN --mount=type=bind,from=build,source=/src/model,target=/tmp/model \
    python -c "from pathlib import Path; from service.settings import shipped_models as m; \
want, got = m(Path('/tmp/model/artifacts')), m(); print('per-category models:', sorted(got)); \
assert sorted(want) == sorted(got), (want, got)"
RUN useradd --create-home --uid 10001 corsair \
    && mkdir -p /data/index \
    && chown corsair:corsair /data/index

# Settings (service/settings.py, CORSAIR_*), all overridable at `docker run -e` / compose.
# The index folder is a named volume in compose: Docker fills an empty named volume with what
# the image holds at that path, so the first start serves the demo catalog and later starts
# serve what the API wrote. Replicas sharing it reload its manifest every RELOAD_INTERVAL_S.
ENV CORSAIR_INDEX_DIR=/data/index \
    CORSAIR_RELOAD_INTERVAL_S=2 \
    CORSAIR_WORKERS=1 \
    CORSAIR_LIMITS__MAX_CONCURRENT=2 \
    CORSAIR_LIMITS__REQUEST_THREADS=2 \
    CORSAIR_FEATURES__ONNX_THREADS=2 \
    OMP_NUM_THREADS=2 \
    NUMBA_CACHE_DIR=/home/corsair/.cache/numba \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    PYTHONUNBUFFERED=1

USER corsair
WORKDIR /home/corsair
# The compiled kernels (numba: the registration engine's, the shared geometry's, the cell grid's, the re-ranking's and the scale search's, the encoder's inputs
# and kernel maps), compiled once here into NUMBA_CACHE_DIR: containers load them at start-up
# instead of compiling them (about 30 s). As the service user: numba uses a cache folder only
# where it can write.
RUN python -c "import service.geometry.kernels, service.registration.kernels.ransac, service.registration.kernels.matching, service.registration.kernels.icp, service.features.invariants, service.features.kernel_maps, service.retrieval.kernels, service.retrieval.scale_search"
# The demo CAD catalog, built by the project's own command at image build time (~12 s).
RUN corsair index demo --out /data/index

EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/ready', timeout=2)"]
CMD ["corsair", "serve", "--host", "0.0.0.0", "--port", "8000"]
