# From the repository root (docker/README.md has the picture and the reasons):
#   docker compose -f docker/compose.yaml up --build
#       one replica on http://localhost:8000, the demo catalog, the index in the volume
#   docker compose -f docker/compose.yaml --profile scale up --build -d lb
#       nginx on http://localhost:8080 in front of CORSAIR_REPLICAS replicas (default 3);
#       change the count with --scale replica=N
#   docker compose -f docker/compose.yaml --profile postgres up --build -d pg-lb
#       the same behind nginx on :8080, the catalog in PostgreSQL 15 (service `postgres`),
#       seeded once from the demo catalog by `migrate`; one of `scale` and `postgres` at a time
# Settings come from the environment (or a .env file beside this one); see `corsair config`.
name: corsair

x-corsair: &corsair
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: corsair:latest
  init: true
  restart: unless-stopped
  environment: &corsair-environment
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

  # The `postgres` profile: the catalog in PostgreSQL, replicas on any host that reaches it.
  postgres:
    image: postgres:15
    profiles: [postgres]
    restart: unless-stopped
    environment:
      POSTGRES_USER: corsair
      POSTGRES_DB: corsair
      POSTGRES_PASSWORD: ${CORSAIR_PG_PASSWORD:-corsair}
    volumes:
      - corsair-catalog-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U corsair -d corsair"]
      interval: 5s
      timeout: 5s
      retries: 12

  # One shot: copies the demo catalog (the image's /data/index) into an empty database; on a
  # later start the database holds a catalog and is left as it is.
  migrate:
    <<: *corsair
    profiles: [postgres]
    restart: "no"
    environment:
      <<: *corsair-environment
      PGPASSWORD: ${CORSAIR_PG_PASSWORD:-corsair}
    command: ["corsair", "index", "migrate", "/data/index",
              "postgresql://corsair@postgres:5432/corsair", "--if-empty"]
    volumes:
      - corsair-index:/data/index
    depends_on:
      postgres:
        condition: service_healthy

  pg-replica:
    <<: *corsair
    profiles: [postgres]
    environment:
      <<: *corsair-environment
      CORSAIR_CATALOG__URL: postgresql://corsair@postgres:5432/corsair
      PGPASSWORD: ${CORSAIR_PG_PASSWORD:-corsair}
    volumes: []
    deploy:
      replicas: ${CORSAIR_REPLICAS:-3}
    networks:
      default:
        aliases: [replica]  # the upstream name of docker/nginx.conf
    depends_on:
      postgres:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully

  pg-lb:
    image: nginx:1.28-alpine
    profiles: [postgres]
    restart: unless-stopped
    ports:
      - "${CORSAIR_LB_PORT:-8080}:80"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      pg-replica:
        condition: service_healthy

volumes:
  corsair-index:
  corsair-catalog-db:
