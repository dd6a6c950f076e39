# From the repository root (docker/README.md has the picture and the reasons):
#   docker compose -f docker/compose.yaml up --build
#       one replica on http://localhost:8000, the demo catalog, the index in the volume
#   docker compose -f docker/compose.yaml --profile scale up --build -d lb
#       nginx on http://localhost:8080 in front of CORSAIR_REPLICAS replicas (default 3);
#       change the count with --scale replica=N
# Settings come from the environment (or a .env file beside this one); see `corsair config`.
name: corsair

x-corsair: &corsair
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: corsair:latest
  init: true
  restart: unless-stopped
  environment:
    CORSAIR_RELOAD_INTERVAL_S: ${CORSAIR_RELOAD_INTERVAL_S:-2}
    CORSAIR_WORKERS: ${CORSAIR_WORKERS:-1}
    CORSAIR_LIMITS__MAX_CONCURRENT: ${CORSAIR_LIMITS__MAX_CONCURRENT:-2}
    CORSAIR_LIMITS__MAX_QUEUED: ${CORSAIR_LIMITS__MAX_QUEUED:-4}
    CORSAIR_LIMITS__REQUEST_THREADS: ${CORSAIR_LIMITS__REQUEST_THREADS:-2}
    CORSAIR_FEATURES__ONNX_THREADS: ${CORSAIR_FEATURES__ONNX_THREADS:-2}
    OMP_NUM_THREADS: ${OMP_NUM_THREADS:-2}
    OPENBLAS_NUM_THREADS: ${OPENBLAS_NUM_THREADS:-1}
    # Passed through only when set: writes (POST/DELETE /models) then need X-API-Key.
    CORSAIR_API_KEY:
  volumes:
    - corsair-index:/data/index

services:
  corsair:
    <<: *corsair
    ports:
      - "${CORSAIR_PORT:-8000}:8000"

  replica:
    <<: *corsair
    profiles: [scale]
    deploy:
      replicas: ${CORSAIR_REPLICAS:-3}

  lb:
    image: nginx:1.28-alpine
    profiles: [scale]
    restart: unless-stopped
    ports:
      - "${CORSAIR_LB_PORT:-8080}:80"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      replica:
        condition: service_healthy

volumes:
  corsair-index:
