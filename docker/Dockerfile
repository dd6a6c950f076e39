# corsair service image: the runtime only (no torch, no compilers), with the demo catalog baked in.
# Build from the repository root:  docker build -f docker/Dockerfile -t corsair .
FROM python:3.11-slim AS runtime

# Open3D's Linux wheel needs these at import time.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY service service
COPY index index
COPY model model
RUN pip install --no-cache-dir .

# The demo CAD catalog, built by the project's own command at image build time.
RUN corsair index demo --out /app/demo-index

RUN useradd --create-home --uid 10001 corsair
USER corsair
ENV CORSAIR_INDEX_DIR=/app/demo-index
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health')"
CMD ["corsair", "serve", "--index", "/app/demo-index", "--host", "0.0.0.0", "--port", "8000"]
