# The production-shaped stack: API + verifier + Redis (append-only) + PostgreSQL + Prometheus +
# Grafana.
#   export POSTGRES_PASSWORD=... REDIS_PASSWORD=... GRAFANA_ADMIN_PASSWORD=...  # required
#   docker compose up --build -d
# See docs/operations.md. Ports are published on loopback only; put a TLS proxy in front.
name: vts-forecast

services:
  api:
    build:
      context: .
      dockerfile: Dockerfile
    image: vts-forecast:latest
    environment:
      VTS_REDIS_URL: "redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD}@redis:6379/0"
      VTS_DATABASE_URL: "postgresql+psycopg://vts:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/vts"
      VTS_METRICS_REQUIRE_KEY: "${VTS_METRICS_REQUIRE_KEY:-false}"
      VTS_FORECAST_LOG_RETENTION_S: "${VTS_FORECAST_LOG_RETENTION_S:-604800}"
      VTS_LOG_LEVEL: "${VTS_LOG_LEVEL:-INFO}"
      # The verifier service below scores the logged forecasts; the API only serves them.
      VTS_VERIFICATION_INTERVAL_S: "0"
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      redis:
        condition: service_healthy
      postgres:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 30s
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true

  # Live verification in a process of its own (`vts verify`, the same image; README "Live
  # verification"): scores the API's logged forecasts as their vessels' reports arrive, moves
  # the live recalibration of radius90_km, and serves its series to Prometheus on 9109.
  verifier:
    image: vts-forecast:latest
    command:
      - python
      - -m
      - service.cli
      - verify
      - --metrics-port
      - "9109"
      - --metrics-host
      - 0.0.0.0
    environment:
      VTS_REDIS_URL: "redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD}@redis:6379/0"
      VTS_DATABASE_URL: "postgresql+psycopg://vts:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/vts"
      VTS_LOG_LEVEL: "${VTS_LOG_LEVEL:-INFO}"
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:9109/metrics', timeout=2).status != 200)"
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 30s
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true

  # AIS from a live NMEA 0183 stream into the API (`vts feed`, the same image; README "Live AIS").
  # Point the source at your receiver or network stream (tcp://host:port; or udp://:port with
  # that port published), create a key (vts keys create --name feed --scope ingest) and uncomment.
  # feed:
  #   image: vts-forecast:latest
  #   command:
  #     - python
  #     - -m
  #     - service.cli
  #     - feed
  #     - tcp://ais-receiver.example:10110
  #     - --api
  #     - http://api:8000
  #     - --metrics-port
  #     - "9108"
  #     - --metrics-host
  #     - 0.0.0.0
  #   environment:
  #     VTS_API_KEY: "${VTS_FEED_API_KEY:?set VTS_FEED_API_KEY (an ingest key)}"
  #   depends_on:
  #     api:
  #       condition: service_healthy
  #   healthcheck:
  #     test:
  #       - CMD
  #       - python
  #       - -c
  #       - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:9108/metrics', timeout=2).status != 200)"
  #     interval: 15s
  #     timeout: 3s
  #     retries: 3
  #   restart: unless-stopped
  #   read_only: true
  #   security_opt:
  #     - no-new-privileges:true

  redis:
    image: redis:7.2-alpine
    environment:
      REDIS_PASSWORD: "${REDIS_PASSWORD:?set REDIS_PASSWORD}"
    command:
      - sh
      - -c
      - exec redis-server --appendonly yes --appendfsync everysec --requirepass "$$REDIS_PASSWORD"
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -a \"$$REDIS_PASSWORD\" --no-auth-warning ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: vts
      POSTGRES_DB: vts
      POSTGRES_PASSWORD: "${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}"
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U vts -d vts"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./deploy/alerts.yml:/etc/prometheus/alerts.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/healthy"]
      interval: 10s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  # Dashboards on http://127.0.0.1:3000 (user admin): ingest, latency, errors, model vs constant
  # velocity by horizon and radius90_km coverage, provisioned from deploy/grafana/.
  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: "${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD}"
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/vts-forecast.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 3s
      retries: 5
    restart: unless-stopped
    security_opt:
      - no-new-privileges:true

volumes:
  redis-data:
  postgres-data:
  prometheus-data:
  grafana-data:
