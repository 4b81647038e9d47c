# EdgeSentry cloud side on one machine: MinIO (S3 with Object Lock), Mosquitto (MQTT) and the
# eds-cloud ingest service built from infra/Dockerfile.
#
# NOT RUN HERE: the machine this was written on has no Docker engine (and no `docker compose`
# plugin), so this file has never been started. It was checked by reading only. The tests use
# infra/services.sh (moto + Mosquitto) instead, which was run.
#
# Usage (Docker Compose v2.23.1 or later, for inline `configs`):
#   docker compose -f infra/docker-compose.yml up --build
# Ports are published on 127.0.0.1 only: ingest 8080, MinIO API 9000 / console 9001, MQTT 1883.
#
# The credentials below are development defaults; override them through the environment
# (EDS_MINIO_USER / EDS_MINIO_PASSWORD) and, beyond development, give the ingest service its own
# MinIO user with a policy like infra/terraform's instead of the root user.

name: edgesentry

x-minio-credentials: &minio-credentials
  MINIO_ROOT_USER: ${EDS_MINIO_USER:-edgesentry}
  MINIO_ROOT_PASSWORD: ${EDS_MINIO_PASSWORD:-edgesentry-dev-secret}

services:
  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment: *minio-credentials
    volumes:
      - minio-data:/data
    ports:
      - "127.0.0.1:9000:9000"
      - "127.0.0.1:9001:9001"
    restart: unless-stopped

  # Creates the evidence bucket with Object Lock (which also enables versioning). Object Lock
  # can only be enabled when a bucket is created; eds-cloud refuses a bucket without it.
  minio-init:
    image: minio/mc:latest
    depends_on:
      - minio
    environment: *minio-credentials
    entrypoint: ["/bin/sh", "-ec"]
    command:
      - |
        i=0
        until mc alias set local http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" >/dev/null 2>&1; do
          i=$$((i + 1))
          [ "$$i" -lt 60 ] || { echo "MinIO did not answer in 60 s" >&2; exit 1; }
          sleep 1
        done
        mc mb --ignore-existing --with-lock local/edgesentry-evidence
        mc version info local/edgesentry-evidence
        mc retention info --default local/edgesentry-evidence || true
    restart: "no"

  mosquitto:
    image: eclipse-mosquitto:2
    configs:
      - source: mosquitto-conf
        target: /mosquitto/config/mosquitto.conf
    ports:
      - "127.0.0.1:1883:1883"
    restart: unless-stopped

  ingest:
    build:
      context: ..
      dockerfile: infra/Dockerfile
    image: edgesentry/eds-cloud:dev
    depends_on:
      minio-init:
        condition: service_completed_successfully
      mosquitto:
        condition: service_started
    environment:
      AWS_ACCESS_KEY_ID: ${EDS_MINIO_USER:-edgesentry}
      AWS_SECRET_ACCESS_KEY: ${EDS_MINIO_PASSWORD:-edgesentry-dev-secret}
      AWS_REGION: us-east-1
      RUST_LOG: ${RUST_LOG:-info}
    configs:
      - source: eds-cloud-toml
        target: /etc/eds-cloud/eds-cloud.toml
    volumes:
      - ingest-data:/var/lib/eds-cloud
    ports:
      - "127.0.0.1:8080:8080"
    restart: unless-stopped

configs:
  mosquitto-conf:
    content: |
      listener 1883 0.0.0.0
      allow_anonymous true
      persistence false
      log_dest stdout
  eds-cloud-toml:
    # docs/api.md § Configuration. Add the fleet's devices under [[devices]].
    # Development: plain HTTP inside the compose network, published on 127.0.0.1 only. For
    # devices and regulators, use [tls] and [access] as in infra/eds-cloud.example.toml.
    content: |
      listen = "0.0.0.0:8080"
      allow_plain_http = true
      cloud_key = "/var/lib/eds-cloud/cloud.key"

      [store]
      kind = "s3"
      bucket = "edgesentry-evidence"
      endpoint = "http://minio:9000"
      region = "us-east-1"
      force_path_style = true
      retention_days = 3650
      create_bucket = false

      [flags.mqtt]
      host = "mosquitto"
      port = 1883
      client_id = "eds-cloud-compose"

      # [[devices]]
      # id = "drone-01"
      # keys = [{ public_key = "<64 hex digits>" }]

volumes:
  minio-data:
  ingest-data:
