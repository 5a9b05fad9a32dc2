# Alerting rules for the vts-forecast service (loaded by deploy/prometheus.yml).
groups:
  - name: vts-forecast
    rules:
      - alert: VtsApiDown
        expr: up{job="vts-forecast"} == 0
        for: 1m
        labels: {severity: page}
        annotations:
          summary: "vts-forecast replica {{ $labels.instance }} is not answering /metrics"
      - alert: VtsVerifierDown
        expr: up{job="vts-verifier"} == 0
        for: 5m
        labels: {severity: ticket}
        annotations:
          summary: "vts verify ({{ $labels.instance }}) is not answering: logged forecasts are not being verified and radius90_km is not recalibrated"
      - alert: VtsWindowStoreUnavailable
        expr: increase(vts_store_unavailable_total[5m]) > 0
        labels: {severity: page}
        annotations:
          summary: "Redis unavailable: ingest answers 503 on {{ $labels.instance }}"
      - alert: VtsModelNotLoaded
        expr: vts_model_loaded == 0
        for: 5m
        labels: {severity: ticket}
        annotations:
          summary: "CNN-PPO model not loaded: forecasts come from the kinematic fallbacks"
      - alert: VtsForecastLogDropping
        expr: increase(vts_forecast_log_dropped_total[15m]) > 0
        labels: {severity: ticket}
        annotations:
          summary: "forecast log dropped {{ $value }} entries in 15 min (database down too long)"
      - alert: VtsForecastLogDatabaseDown
        expr: vts_forecast_log_database_up == 0
        for: 2m
        labels: {severity: page}
        annotations:
          summary: "database unreachable: forecast log buffering ({{ $labels.instance }})"
      - alert: VtsSlowForecasts
        expr: >
          histogram_quantile(0.99,
            sum by (le) (rate(vts_forecast_duration_seconds_bucket{kind="single"}[5m]))) > 0.05
        for: 10m
        labels: {severity: ticket}
        annotations:
          summary: "single-vessel forecast p99 above 50 ms for 10 min"
      - alert: VtsRadiusCoverageLow
        expr: >
          (sum by (horizon_h) (increase(vts_forecast_within_radius_total[6h]))
            / sum by (horizon_h) (increase(vts_forecast_scored_total[6h])) < 0.85)
          and sum by (horizon_h) (increase(vts_forecast_scored_total[6h])) > 200
        for: 30m
        labels: {severity: ticket}
        annotations:
          summary: "radius90_km covers only {{ $value | humanizePercentage }} at {{ $labels.horizon_h }} h over 6 h: recalibrate on local data"
