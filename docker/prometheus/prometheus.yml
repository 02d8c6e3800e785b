# Prometheus for the compose stack (profile "dashboard"): every worker's /metrics, with the
# deployment's bearer token from the shared volume, and every robot's own metrics
# (python -m clients.drive --metrics-port 9100). A target of an inactive profile shows as down.
global:
  scrape_interval: 1s   # the demo's robots drive for about 20 s
  evaluation_interval: 1s

scrape_configs:
  - job_name: skeptic
    authorization:
      credentials_file: /run/skeptic/token
    static_configs:
      - targets: ["skeptic:8000", "skeptic-franka:8000", "worker-1:8000", "worker-2:8000"]
  - job_name: robots
    static_configs:
      - targets: ["sim-dubins:9100", "sim-franka:9100", "sim-fleet-1:9100", "sim-fleet-2:9100"]
