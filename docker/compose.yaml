# docker compose -f docker/compose.yaml up   (from the repository root)
services:
  corsair:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8000:8000"
    environment:
      CORSAIR_RANSAC__MAX_ITERATIONS: "20000"
