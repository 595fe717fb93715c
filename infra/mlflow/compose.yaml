# A team's MLflow tracking server: PostgreSQL as the backend store, an S3-compatible artifact store (MinIO here;
# S3 / GCS in the cloud), the server proxying artifacts so clients need no bucket credentials.
#   cp infra/mlflow/env.example infra/mlflow/.env    # then set the passwords
#   docker compose -f infra/mlflow/compose.yaml up -d
# Clients (acot commands, Ray workers) set MLFLOW_TRACKING_URI=http://<host>:5000, or mlflow.tracking_uri=.
name: acot-mlflow
services:
  postgres:
    image: postgres:17
    restart: unless-stopped
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set it in infra/mlflow/.env}
      POSTGRES_DB: mlflow
    volumes: [postgres:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      retries: 20
  minio:
    image: minio/minio:RELEASE.2025-09-07T16-13-09Z
    restart: unless-stopped
    command: server /data --console-address :9001
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:?set it in infra/mlflow/.env}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set it in infra/mlflow/.env}
    volumes: [minio:/data]
    ports: ["9001:9001"]
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      retries: 20
  bucket:  # creates the artifact bucket once
    image: minio/mc:RELEASE.2025-08-13T08-35-41Z
    depends_on: {minio: {condition: service_healthy}}
    entrypoint: >-
      sh -c "mc alias set local http://minio:9000 $${MINIO_ROOT_USER} $${MINIO_ROOT_PASSWORD}
      && mc mb --ignore-existing local/mlflow"
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD}
  mlflow:
    image: ghcr.io/mlflow/mlflow:v3.18.0
    restart: unless-stopped
    depends_on:
      postgres: {condition: service_healthy}
      bucket: {condition: service_completed_successfully}
    environment:
      MLFLOW_S3_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD}
      MLFLOW_DISABLE_TELEMETRY: "true"
    command: >-
      sh -c "pip install --no-cache-dir psycopg2-binary==2.9.11 boto3==1.40.55 &&
      mlflow server --host 0.0.0.0 --port 5000
      --backend-store-uri postgresql://mlflow:$${POSTGRES_PASSWORD}@postgres:5432/mlflow
      --artifacts-destination s3://mlflow/artifacts --serve-artifacts
      --allowed-hosts '*'"
    ports: ["5000:5000"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health')"]
      interval: 10s
      retries: 30
volumes:
  postgres: {}
  minio: {}
