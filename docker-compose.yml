# prefeval in production: PostgreSQL (the results, the source of truth for every job), Redis
# (the Celery broker), an MLflow tracking server (its own PostgreSQL database, artifacts on a
# volume), a one-shot migration, and the workers.
#
#   docker compose up -d --build              # everything, one worker
#   docker compose up -d --scale worker=4     # more workers (one process each)
#   docker compose run --rm worker prefeval --help
#   MLflow UI: http://localhost:5000
#
# The app services read their settings from the environment (service/settings.py,
# Settings.ENVIRONMENT); they share it through the x-prefeval-env anchor below. The passwords
# are those of a local stack: change them (here, in docker/postgres-init.sql and in the
# mlflow command) before this runs anywhere else.

x-prefeval-env: &prefeval-env
  # The plain form; prefeval gives it the psycopg 3 driver.
  PREFEVAL_DATABASE_URL: postgresql://prefeval:prefeval@postgres/prefeval
  PREFEVAL_BROKER_URL: redis://redis:6379/0
  MLFLOW_TRACKING_URI: http://mlflow:5000
  PREFEVAL_QUEUE: prefeval
  PREFEVAL_CHUNK_SIZE: "16"
  PREFEVAL_MAX_ATTEMPTS: "3"
  PREFEVAL_LEASE_SECONDS: "300"
  PREFEVAL_SWEEP_SECONDS: "60"
  # One torch thread per worker process: scale with --scale worker=N, not threads.
  PREFEVAL_TORCH_THREADS: "1"
  # Workers below the API's priority where they share a host (0 on a machine of their own).
  PREFEVAL_WORKER_NICE: "10"
  PREFEVAL_BROKER_TIMEOUT_SECONDS: "5"
  PREFEVAL_TRACKING_TIMEOUT_SECONDS: "10"

x-prefeval-image: &prefeval-image
  build: .
  image: prefeval:latest

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: prefeval
      POSTGRES_PASSWORD: prefeval
      POSTGRES_DB: prefeval
    volumes:
      - postgres-data:/var/lib/postgresql/data
      # Creates the `mlflow` role and database on first start.
      - ./docker/postgres-init.sql:/docker-entrypoint-initdb.d/10-mlflow.sql:ro
    healthcheck:
      # Over TCP: the image's init-time server listens on the socket only, so this passes once
      # initialisation (the init script included) is over.
      test: ["CMD-SHELL", "pg_isready -h 127.0.0.1 -U \"$$POSTGRES_USER\" -d \"$$POSTGRES_DB\""]
      interval: 5s
      timeout: 5s
      retries: 20
      start_period: 10s
    restart: unless-stopped

  redis:
    image: redis:7
    # Append-only file: queued messages survive a restart. noeviction: a full Redis refuses
    # writes rather than silently dropping messages.
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  mlflow:
    <<: *prefeval-image
    command:
      - mlflow
      - server
      - --host
      - 0.0.0.0
      - --port
      - "5000"
      - --backend-store-uri
      - postgresql+psycopg://mlflow:mlflow@postgres/mlflow
      - --serve-artifacts
      - --artifacts-destination
      - /mlartifacts
      # Host headers the server accepts: the workers reach it as mlflow:5000, a browser on this
      # machine as localhost:5000. (MLflow's default admits only localhost and IP addresses.)
      - --allowed-hosts
      - mlflow,mlflow:5000,localhost,localhost:*,127.0.0.1,127.0.0.1:*
    volumes:
      - mlflow-artifacts:/mlartifacts
    ports:
      - "5000:5000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 12
      # The first start creates MLflow's tables.
      start_period: 60s
    restart: unless-stopped

  migrate:
    <<: *prefeval-image
    command: ["prefeval", "db", "upgrade"]
    environment: *prefeval-env
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  worker:
    <<: *prefeval-image
    # One process per container; no container_name and no published ports, so that
    # `docker compose up --scale worker=N` works.
    command: ["prefeval", "worker", "--concurrency", "1"]
    environment: *prefeval-env
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
      mlflow:
        condition: service_healthy
    # A job a stopped worker leaves behind goes back to the queue (acks_late); this gives the
    # one in hand time to finish first.
    stop_grace_period: 60s
    restart: unless-stopped

  api:
    <<: *prefeval-image
    # The HTTP API for study apps; the admin token comes from the shell or an .env file.
    command: ["prefeval", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *prefeval-env
      PREFEVAL_ADMIN_TOKEN: ${PREFEVAL_ADMIN_TOKEN:?set PREFEVAL_ADMIN_TOKEN to a long random string}
    ports:
      - "8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 6
    restart: unless-stopped

volumes:
  postgres-data:
  redis-data:
  mlflow-artifacts:
