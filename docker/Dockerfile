# pwm, CPU image: the API (`pwm serve`) and the worker (`pwm worker`) run from this one image.
# Build from the repository root:  docker build -f docker/Dockerfile -t pwm:cpu .
FROM python:3.11-slim-bookworm AS base

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PWM_DATA_DIR=/var/lib/pwm

# libgomp for torch's OpenMP; curl for the HEALTHCHECK; nothing else. Not pinned: bookworm's security updates
# replace exact versions, and a pin that no longer exists breaks the build.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 curl \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/pwm

# torch first, the CPU build from PyTorch's CPU index: an unpinned torch from PyPI is a multi-GB CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

# Dependencies before the source, so code changes do not reinstall them.
COPY pyproject.toml README.md ./
COPY service ./service
COPY cli ./cli
COPY worldmodel ./worldmodel
COPY replay ./replay
COPY api ./api
COPY perception ./perception
COPY sim ./sim
COPY storage ./storage
COPY durable ./durable
# An unprivileged user (numeric, so Kubernetes' runAsNonRoot can verify it) owns only the data folder.
RUN pip install . \
 && useradd --system --uid 10001 --home-dir /var/lib/pwm --create-home pwm
USER 10001
VOLUME ["/var/lib/pwm"]
EXPOSE 8000

# The API's check, for the default CMD; other commands set their own (compose: the worker runs
# `pwm worker --check`, the one-shot services none).
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
  CMD ["curl", "-fsS", "http://127.0.0.1:8000/healthz"]

# The API by default; the compose file runs `pwm worker` and `pwm bootstrap` from the same image. On 0.0.0.0 it
# needs PWM_API_KEY (or PWM_API__ALLOW_OPEN=true): without either it refuses to start, with exit code 2.
CMD ["pwm", "serve", "--host", "0.0.0.0", "--port", "8000"]
