# reeflift with PostgreSQL and Redis: docker compose up --build
# Create a key: docker compose run --rm api reeflift keys create --lab mylab --role write
x-reeflift-env: &reeflift-env
  REEFLIFT_DATABASE_URL: postgresql+psycopg2://reeflift:reeflift@postgres:5432/reeflift
  REEFLIFT_BROKER_URL: redis://redis:6379/0
  REEFLIFT_STORAGE_DIR: /data/store
  # REEFLIFT_VISIBILITY_TIMEOUT: "90600"     # default: longest hard time limit + 1 h
  # REEFLIFT_JOB_STALE_SECONDS: "120"        # dead-worker detection (heartbeat age)
  # REEFLIFT_API_WORKERS: "4"                # API processes (default 1): more where the host has cores to spare

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: reeflift
      POSTGRES_PASSWORD: reeflift
      POSTGRES_DB: reeflift
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U reeflift"]
      interval: 5s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 20

  migrate:
    build: .
    environment: *reeflift-env
    command: ["reeflift", "db", "upgrade"]
    depends_on:
      postgres: {condition: service_healthy}

  api:
    build: .
    environment: *reeflift-env
    command: ["sh", "-c", "exec uvicorn --factory services.api.app:create_app --host 0.0.0.0 --port 8000 --workers \"$${REEFLIFT_API_WORKERS:-1}\""]
    ports: ["8000:8000"]
    volumes: [store:/data/store]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}

  worker:
    build: .
    environment: *reeflift-env
    command: ["reeflift", "worker", "--queues", "cpu,gpu", "--concurrency", "2"]
    volumes: [store:/data/store]
    stop_grace_period: 60s
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    # GPU machine: run a second worker service with --queues gpu --pool solo and
    # deploy.resources.reservations.devices: [{capabilities: [gpu]}]

volumes:
  pgdata:
  redisdata:
  store:
