# errxfer beside live sensor feeds: a zenoh router (TLS, one identity per feed and service, access
# control), two correction instances (one per radar), the tracker and the viewer;
# `docker-compose --profile sim up` adds the simulator. Set-up first (deploy/README.md):
#   errxfer deploy-config deploy/deployment.toml --out deploy   # credentials, env files
#   deploy/tls/make-certs.sh deploy/secrets/tls                  # CA, router certificate
# Both write into deploy/secrets/ (git-ignored); the router gets only its own certificate, its
# key and the CA certificate, each service only the CA certificate.

x-errxfer: &errxfer
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: errxfer:0.1.0
  restart: unless-stopped
  depends_on:
    router:
      condition: service_healthy  # its healthcheck: the router's port takes connections
  stop_grace_period: 10s
  # Prometheus metrics (off): ERRXFER_METRICS_PORT=9464 and ERRXFER_METRICS_HOST=0.0.0.0 in the
  # service's env file, and its port published on the host's loopback, one port per service:
  # ports: ["127.0.0.1:9464:9464"]

x-ca: &ca ./deploy/secrets/tls/ca.pem:/etc/errxfer/ca.pem:ro

services:
  router:
    # Pinned to the eclipse-zenoh version in pyproject.toml (1.10).
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
      - ./deploy/secrets/credentials.txt:/etc/zenoh/credentials.txt:ro
      - ./deploy/secrets/tls/router:/etc/zenoh/tls:ro
    ports:
      - "7447:7447"
    restart: unless-stopped
    healthcheck:
      # The image is alpine with busybox (eclipse-zenoh/ci, publish-crates-docker/Dockerfile),
      # whose nc is built with NC_110_COMPAT: -z (connect, send nothing) and -w (time-out).
      test: ["CMD-SHELL", "nc -z -w 2 127.0.0.1 7447"]
      interval: 10s
      timeout: 3s
      retries: 5

  correction-a:
    <<: *errxfer
    command: ["correct", "--sensor", "R1", "--instance", "a"]
    env_file: [deploy/env/common.env, deploy/env/correction.env, deploy/secrets/env/correction-a.env]
    volumes:
      - correction-state:/var/lib/errxfer
      - *ca
    healthcheck:
      test: ["CMD", "errxfer", "alive", "correction/a"]
      interval: 15s
      timeout: 5s
      retries: 3

  correction-b:
    <<: *errxfer
    command: ["correct", "--sensor", "R2", "--instance", "b"]
    env_file: [deploy/env/common.env, deploy/env/correction.env, deploy/secrets/env/correction-b.env]
    volumes:
      - correction-state:/var/lib/errxfer
      - *ca
    healthcheck:
      test: ["CMD", "errxfer", "alive", "correction/b"]
      interval: 15s
      timeout: 5s
      retries: 3

  tracker:
    <<: *errxfer
    command: ["track"]
    env_file: [deploy/env/common.env, deploy/env/tracker.env, deploy/secrets/env/tracker.env]
    volumes:
      - *ca
    healthcheck:
      test: ["CMD", "errxfer", "alive", "tracker"]
      interval: 15s
      timeout: 5s
      retries: 3

  viewer:
    <<: *errxfer
    command: ["view", "--serve-web", "--web-bind", "0.0.0.0", "--save", "/data/live.rrd"]
    env_file: [deploy/env/common.env, deploy/env/viewer.env, deploy/secrets/env/viewer.env]
    ports:
      - "127.0.0.1:9090:9090"
      - "127.0.0.1:9876:9876"
    volumes:
      - viewer-data:/data
      - *ca
    healthcheck:
      test: ["CMD", "errxfer", "alive", "viewer"]
      interval: 15s
      timeout: 5s
      retries: 3

  simulator:
    <<: *errxfer
    profiles: ["sim"]
    restart: "no"
    command: ["simulate", "--scenario", "/app/deploy/scenarios/two-radars.toml", "--speed", "1",
              "--wait-for", "correction"]
    env_file: [deploy/env/common.env, deploy/secrets/env/simulator.env]
    volumes:
      - *ca

volumes:
  correction-state:
  viewer-data:
