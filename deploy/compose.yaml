# levee as a small fleet on one host: PostgreSQL, one API node, N workers, one shared volume.
#   docker compose -f deploy/compose.yaml up -d --build --scale worker=3
#   docker compose -f deploy/compose.yaml run --rm api apikey create --name me \
#       --database postgres://levee:levee@postgres:5432/levee
# The API binds 0.0.0.0, so writes need an API key (create one as above).
name: levee

x-database: &database "postgres://levee:${LEVEE_DB_PASSWORD:-levee}@postgres:5432/levee"

services:
  postgres:
    image: postgres:17
    environment:
      POSTGRES_USER: levee
      POSTGRES_PASSWORD: ${LEVEE_DB_PASSWORD:-levee}
      POSTGRES_DB: levee
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U levee -d levee"]
      interval: 5s
      timeout: 3s
      retries: 20

  api:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: levee:latest
    command:
      - serve
      - --bind
      - 0.0.0.0:8080
      - --data-dir
      - /var/lib/levee
      - --database
      - *database
      - --workers
      - "0"
    ports:
      - "8080:8080"
    volumes:
      - jobs:/var/lib/levee
    depends_on:
      postgres:
        condition: service_healthy
    stop_grace_period: 15s
    restart: unless-stopped

  worker:
    image: levee:latest
    command:
      - worker
      - --database
      - *database
      - --data-dir
      - /var/lib/levee
      - --threads-per-job
      - ${LEVEE_THREADS_PER_JOB:-2}
      - --max-jobs
      - ${LEVEE_MAX_JOBS:-1}
    volumes:
      - jobs:/var/lib/levee
    depends_on:
      postgres:
        condition: service_healthy
      api:
        condition: service_started
    deploy:
      replicas: 2
    stop_grace_period: 15s
    restart: unless-stopped

volumes:
  pgdata: {}
  jobs: {}
