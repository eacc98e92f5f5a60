# pwm on PostgreSQL: the API, one (or more: `--scale worker=N`) worker, and the database.
#   PWM_API_KEY=<a secret> docker compose -f docker/compose.yaml up --build
# API and worker share the data volume (blobs, uploads, checkpoints) and the database (index, jobs, models).
#
# The API listens on 0.0.0.0 inside its container, so it needs a key: compose refuses to start without
# PWM_API_KEY (export it, or put `PWM_API_KEY=...` in docker/.env). Uploads, promotions and other mutating calls
# then need the header `X-API-Key`; reads stay open. (`pwm serve` itself refuses a non-loopback bind without a
# key unless PWM_API__ALLOW_OPEN=true, for a network where anyone may train the model.)
#
# A fresh stack answers at once: `pwm serve` registers the shipped base models on an empty registry before it
# serves, and the one-shot `bootstrap` service queues the simulated drives `pwm run` makes on an empty buffer, for
# the worker to ingest and fine-tune on. It does nothing once the buffer holds a log; set
# PWM_SCHEDULER__BOOTSTRAP_LOGS=0 in x-pwm-env to start with no simulated data.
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
    healthcheck:  # a one-shot job: the image's check is the API's
      disable: true

  api:
    image: pwm:cpu
    environment:
      <<: *pwm-env
      PWM_API__HOST: 0.0.0.0
      PWM_API_KEY: ${PWM_API_KEY:?set PWM_API_KEY (the key mutating API calls need; see the top of docker/compose.yaml)}
    command: ["pwm", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    volumes:
      - pwmdata:/var/lib/pwm
    depends_on:
      migrate:
        condition: service_completed_successfully
    # Liveness, not readiness (/readyz): with base models switched off no model is loaded until the worker trains
    # one, and the worker waits for this check.
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 60s

  bootstrap:
    image: pwm:cpu
    environment: *pwm-env
    command: ["pwm", "bootstrap"]
    volumes:
      - pwmdata:/var/lib/pwm
    depends_on:
      migrate:
        condition: service_completed_successfully
    restart: "no"
    healthcheck:  # a one-shot job: the image's API check would fail it for as long as it simulates
      disable: true

  worker:
    image: pwm:cpu
    environment: *pwm-env
    command: ["pwm", "worker"]
    volumes:
      - pwmdata:/var/lib/pwm
    depends_on:
      migrate:
        condition: service_completed_successfully
      # After the API, which registers the base models: two processes materialising them at once would race.
      api:
        condition: service_healthy
    # The worker's own check, not the image's HTTP one (no API listens in this container): its heartbeat file,
    # touched every poll and every job heartbeat, younger than scheduler.lease_s. The start period covers
    # registering the base models.
    healthcheck:
      test: ["CMD", "pwm", "worker", "--check"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 120s

volumes:
  pgdata:
  pwmdata:
