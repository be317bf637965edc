# preflab on one host: the labelling server and the trainer worker share the data volume
# (clips, segments, checkpoints, and the SQLite file) and the database.
#
#   PREFLAB_SECRET=$(python -c 'import secrets; print(secrets.token_urlsafe(32))') docker compose up -d
#
# PostgreSQL instead of SQLite: start the "postgres" profile and point the URL at it
# (docs/operators.md):
#   PREFLAB_DATABASE_URL=postgresql+psycopg://preflab:preflab@postgres:5432/preflab \
#     docker compose --profile postgres up -d
#
# tests/test_compose.py checks this file: commands exist in the CLI, env vars are settings.
x-preflab: &preflab
  build: .
  image: preflab:latest
  volumes:
    - preflab-data:/data
  environment:
    PREFLAB_DATA_DIR: /data
    PREFLAB_DATABASE_URL: ${PREFLAB_DATABASE_URL:-sqlite:////data/preflab.db}
    PREFLAB_SECRET: ${PREFLAB_SECRET:?set PREFLAB_SECRET to a long random string}
    MUJOCO_GL: egl

services:
  # The schema first: server and worker start only after it exits 0.
  migrate:
    <<: *preflab
    command: ["preflab", "db", "upgrade"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy
        required: false  # only when the postgres profile is on

  server:
    <<: *preflab
    # migrate already upgraded the schema; --no-upgrade keeps two processes from racing.
    command: ["preflab", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-upgrade"]
    ports:
      - "${PREFLAB_PORT:-8000}:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    <<: *preflab
    # One trainer process per active experiment; it picks up experiments created later.
    command: ["preflab", "worker", "--all"]
    depends_on:
      migrate:
        condition: service_completed_successfully
    # SIGTERM lets the worker finish its current step and release its lock.
    stop_grace_period: 60s
    restart: unless-stopped

  postgres:
    image: postgres:16
    profiles: ["postgres"]
    environment:
      POSTGRES_USER: preflab
      POSTGRES_PASSWORD: preflab
      POSTGRES_DB: preflab
    volumes:
      - preflab-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U preflab -d preflab"]
      interval: 5s
      retries: 10
    restart: unless-stopped

volumes:
  preflab-data:
  preflab-pg:
