# preflab on one host: the labelling server and the trainer worker share the data volume
# and the database. SQLite by default; for PostgreSQL start with the "postgres" profile:
#   PREFLAB_DATABASE_URL=postgresql+psycopg://preflab:preflab@postgres:5432/preflab \
#     docker compose --profile postgres up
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
  migrate:
    <<: *preflab
    command: ["preflab", "db", "upgrade"]
    restart: "no"

  server:
    <<: *preflab
    command: ["preflab", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
    restart: unless-stopped

  worker:
    <<: *preflab
    command: ["preflab", "worker", "--all"]
    depends_on:
      migrate:
        condition: service_completed_successfully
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
      test: ["CMD-SHELL", "pg_isready -U preflab"]
      interval: 5s
      retries: 10

volumes:
  preflab-data:
  preflab-pg:
