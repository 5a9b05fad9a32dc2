# Prometheus for docker-compose.yml: scrapes every API replica's /metrics and the verifier's.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - /etc/prometheus/alerts.yml

scrape_configs:
  - job_name: vts-forecast
    metrics_path: /metrics
    scrape_interval: 10s
    scrape_timeout: 5s
    static_configs:
      - targets: ["api:8000"]
        labels:
          service: vts-forecast
  # The live verification (docker-compose.yml's verifier service, `vts verify`).
  - job_name: vts-verifier
    metrics_path: /metrics
    scrape_interval: 10s
    scrape_timeout: 5s
    static_configs:
      - targets: ["verifier:9109"]
        labels:
          service: vts-verifier
  # The vts feed (docker-compose.yml's commented feed service): uncomment with it.
  # - job_name: vts-feed
  #   static_configs:
  #     - targets: ["feed:9108"]
  #       labels:
  #         service: vts-feed
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
