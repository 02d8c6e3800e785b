# The containerised simulation demo (docs/design.md, The house): a zenoh router, the Skeptic service
# (an image without torch) and a Dubins simulator driving episodes at 15 Hz through the router.
#
#   docker compose up --build --abort-on-container-exit --exit-code-from sim-dubins
#
# ends with the simulator's outcome table. `docker compose --profile franka up` adds the Franka
# pair once exported_models/franka exists. Every zenoh endpoint is explicit (tcp/zenoh:7447):
# multicast scouting is off everywhere, since container networks drop multicast. The service and
# the simulators are zenoh clients of the router (--zenoh-mode client). Without Docker, the same
# scenario is one command: python -m clients.demo_compose --bundle exported_models/dubins
#
# `docker compose --profile fleet up` adds a fleet (docs/deploy.md): two workers sharing robots by
# shard through the router (--fleet dubins), nginx in front of them for HTTP, and two simulators,
# one over each. Without Docker: python -m clients.demo_fleet [--transport http]
name: skeptic

services:
  token:
    # one random bearer token per deployment, shared with the service and the simulators
    # through the `token` volume (never in the image or the repository)
    build:
      context: .
      dockerfile: docker/Dockerfile.service
    image: skeptic-service:local
    user: "0"
    command: ["python", "-m", "service.auth", "--generate", "/run/skeptic/token", "--mode", "0644"]
    volumes:
      - token:/run/skeptic
    restart: "no"

  zenoh:
    image: ${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    init: true
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./docker/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "127.0.0.1:7447:7447"   # zenoh, for a robot or a tool on the host
      - "127.0.0.1:8000:8000"   # the REST plugin: curl http://127.0.0.1:8000/skeptic/dubins/model
    environment:
      RUST_LOG: "warn"
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null 'http://127.0.0.1:8000/@/*/router' || exit 1"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 5s

  skeptic:
    build:
      context: .
      dockerfile: docker/Dockerfile.service
    image: skeptic-service:local
    command:
      - python
      - -m
      - service
      - --bundle
      - exported_models/dubins
      - --trusted-key
      - keys/skeptic-bundles.pub
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --zenoh-connect
      - tcp/zenoh:7447
      - --zenoh-mode
      - client
      - --robot
      - dubins
      - --log-dir
      - /data/audit
      - --token-file
      - /run/skeptic/token
    ports:
      - "127.0.0.1:8080:8000"   # HTTP: http://127.0.0.1:8080/docs
    volumes:
      - audit:/data/audit
      - token:/run/skeptic:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health/ready', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 20s
    restart: on-failure
    depends_on:
      token:
        condition: service_completed_successfully
      zenoh:
        condition: service_healthy

  sim-dubins:
    build:
      context: .
      dockerfile: docker/Dockerfile.sim
    image: skeptic-sim:local
    command:
      - python
      - -m
      - clients.drive
      - --token-file
      - /run/skeptic/token
      - --env
      - dubins
      - --zenoh
      - tcp/zenoh:7447
      - --zenoh-mode
      - client
      - --robot
      - dubins
      - --rate
      - "15"
      - --filter
      - pessimistic
      - --episodes
      - "5"
      - --seed
      - "0"
      - --slip-factor
      - "1.5"
    restart: "no"
    volumes:
      - token:/run/skeptic:ro
    depends_on:
      token:
        condition: service_completed_successfully
      skeptic:
        condition: service_healthy

  # ---- profile franka: the GlobeShelf simulator (envs/globe_shelf.py) on exported_models/franka ----

  skeptic-franka:
    profiles: [franka]
    build:
      context: .
      dockerfile: docker/Dockerfile.service
    image: skeptic-service:local
    command:
      - python
      - -m
      - service
      - --bundle
      - exported_models/franka
      - --trusted-key
      - keys/skeptic-bundles.pub
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --zenoh-connect
      - tcp/zenoh:7447
      - --zenoh-mode
      - client
      - --robot
      - franka
      - --log-dir
      - /data/audit
      - --token-file
      - /run/skeptic/token
    ports:
      - "127.0.0.1:8081:8000"
    volumes:
      - audit:/data/audit
      - token:/run/skeptic:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health/ready', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 30s
    restart: on-failure
    depends_on:
      token:
        condition: service_completed_successfully
      zenoh:
        condition: service_healthy

  sim-franka:
    profiles: [franka]
    build:
      context: .
      dockerfile: docker/Dockerfile.sim-franka
    image: skeptic-sim-franka:local
    command:
      - python
      - -m
      - clients.drive
      - --token-file
      - /run/skeptic/token
      - --env
      - franka
      - --zenoh
      - tcp/zenoh:7447
      - --zenoh-mode
      - client
      - --robot
      - franka
      - --rate
      - "10"
      - --filter
      - pessimistic
      - --episodes
      - "5"
      - --seed
      - "0"
    restart: "no"
    volumes:
      - token:/run/skeptic:ro
    depends_on:
      token:
        condition: service_completed_successfully
      skeptic-franka:
        condition: service_healthy

  # ---- profile fleet: two workers sharing robots by shard, nginx in front (docs/deploy.md) ----

  worker-1:
    profiles: [fleet]
    build:
      context: .
      dockerfile: docker/Dockerfile.service
    image: skeptic-service:local
    command:
      - python
      - -m
      - service
      - --bundle
      - exported_models/dubins
      - --trusted-key
      - keys/skeptic-bundles.pub
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --zenoh-connect
      - tcp/zenoh:7447
      - --zenoh-mode
      - client
      - --fleet
      - dubins
      - --fleet-worker
      - worker-1
      - --log-dir
      - /data/audit/worker-1
      - --token-file
      - /run/skeptic/token
    volumes:
      - audit:/data/audit
      - token:/run/skeptic:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health/ready', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 20s
    restart: on-failure
    depends_on:
      token:
        condition: service_completed_successfully
      zenoh:
        condition: service_healthy

  worker-2:
    profiles: [fleet]
    build:
      context: .
      dockerfile: docker/Dockerfile.service
    image: skeptic-service:local
    command:
      - python
      - -m
      - service
      - --bundle
      - exported_models/dubins
      - --trusted-key
      - keys/skeptic-bundles.pub
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --zenoh-connect
      - tcp/zenoh:7447
      - --zenoh-mode
      - client
      - --fleet
      - dubins
      - --fleet-worker
      - worker-2
      - --log-dir
      - /data/audit/worker-2
      - --token-file
      - /run/skeptic/token
    volumes:
      - audit:/data/audit
      - token:/run/skeptic:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health/ready', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 20s
    restart: on-failure
    depends_on:
      token:
        condition: service_completed_successfully
      zenoh:
        condition: service_healthy

  proxy:
    # nginx (Debian's) in front of the workers: POST /step by consistent hashing of X-Episode-Id
    profiles: [fleet]
    build:
      context: .
      dockerfile: docker/Dockerfile.proxy
    image: skeptic-proxy:local
    ports:
      - "127.0.0.1:8090:8080"   # HTTP to the fleet: http://127.0.0.1:8090/model
    restart: on-failure
    depends_on:
      worker-1:
        condition: service_healthy
      worker-2:
        condition: service_healthy

  sim-fleet-1:
    profiles: [fleet]
    build:
      context: .
      dockerfile: docker/Dockerfile.sim
    image: skeptic-sim:local
    command:
      - python
      - -m
      - clients.drive
      - --token-file
      - /run/skeptic/token
      - --env
      - dubins
      - --zenoh
      - tcp/zenoh:7447
      - --zenoh-mode
      - client
      - --fleet
      - dubins
      - --robot
      - dubins-1
      - --rate
      - "15"
      - --filter
      - pessimistic
      - --episodes
      - "5"
      - --seed
      - "1"
    restart: "no"
    volumes:
      - token:/run/skeptic:ro
    depends_on:
      token:
        condition: service_completed_successfully
      worker-1:
        condition: service_healthy
      worker-2:
        condition: service_healthy

  sim-fleet-2:
    profiles: [fleet]
    build:
      context: .
      dockerfile: docker/Dockerfile.sim
    image: skeptic-sim:local
    command:
      - python
      - -m
      - clients.drive
      - --token-file
      - /run/skeptic/token
      - --env
      - dubins
      - --url
      - http://proxy:8080
      - --rate
      - "15"
      - --filter
      - pessimistic
      - --episodes
      - "5"
      - --seed
      - "2"
    restart: "no"
    volumes:
      - token:/run/skeptic:ro
    depends_on:
      token:
        condition: service_completed_successfully
      proxy:
        condition: service_started

volumes:
  audit: {}
  token: {}
