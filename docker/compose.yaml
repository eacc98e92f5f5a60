# pwm on PostgreSQL: the API, one (or more: `--scale worker=N`) worker, and the database.
#   docker compose -f docker/compose.yaml up --build
# API and worker share the data volume (blobs, uploads, checkpoints) and the database (index, jobs, models).
name: pwm

x-pwm-env: &pwm-env
  PWM_DATABASE_URL: postgresql+psycopg://pwm:pwm@db:5432/pwm
  PWM_DATA_DIR: /var/lib/pwm
  PWM_LOG_LEVEL: INFO

services:
  db:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: pwm
      POSTGRES_PASSWORD: pwm
      POSTGRES_DB: pwm
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U pwm -d pwm"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: pwm:cpu
    environment: *pwm-env
    command: ["pwm", "db", "upgrade"]
    depends_on:
      db:
        condition: service_healthy
    restart: "no"

  api:
    image: pwm:cpu
    environment:
      <<: *pwm-env
      PWM_API__HOST: 0.0.0.0
    command: ["pwm", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    volumes:
      - pwmdata:/var/lib/pwm
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 30s

  worker:
    image: pwm:cpu
    environment: *pwm-env
    command: ["pwm", "worker"]
    volumes:
      - pwmdata:/var/lib/pwm
    depends_on:
      migrate:
        condition: service_completed_successfully
      api:
        condition: service_healthy

volumes:
  pgdata:
  pwmdata:
