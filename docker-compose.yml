# errxfer beside live sensor feeds: a zenoh router with access control, two correction instances
# (one per radar), the tracker and the viewer. `docker-compose --profile sim up` adds the
# simulator; `--profile tls` adds a TLS router on 7448 (certificates: deploy/tls/make-certs.sh
# deploy/tls). Credentials are deploy/zenoh/credentials.txt and deploy/env/*.env: change them.
version: "3.9"

x-errxfer: &errxfer
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: errxfer:0.1.0
  restart: unless-stopped
  depends_on:
    - router
  stop_grace_period: 10s

services:
  router:
    # Pinned to the eclipse-zenoh version in pyproject.toml (1.10).
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh:/etc/zenoh:ro
    ports:
      - "7447:7447"
    restart: unless-stopped
    healthcheck:
      test: ["CMD-SHELL", "nc -z 127.0.0.1 7447"]
      interval: 10s
      timeout: 3s
      retries: 5

  router-tls:
    image: eclipse/zenoh:1.10.2
    profiles: ["tls"]
    command:
      - "-c"
      - "/etc/zenoh/router.json5"
      - "--cfg"
      - 'listen/endpoints:["tls/0.0.0.0:7448"]'
      - "--cfg"
      - 'transport/link/tls:{"listen_certificate":"/etc/zenoh/tls/router.pem","listen_private_key":"/etc/zenoh/tls/router-key.pem","root_ca_certificate":"/etc/zenoh/tls/ca.pem","enable_mtls":false}'
    volumes:
      - ./deploy/zenoh:/etc/zenoh:ro
      - ./deploy/tls:/etc/zenoh/tls:ro
    ports:
      - "7448:7448"
    restart: unless-stopped

  correction-a:
    <<: *errxfer
    command: ["correct", "--sensor", "R1", "--instance", "a"]
    env_file: [deploy/env/common.env, deploy/env/correction.env]
    volumes:
      - correction-state:/var/lib/errxfer
    healthcheck:
      test: ["CMD", "errxfer", "alive", "correction/a"]
      interval: 15s
      timeout: 5s
      retries: 3

  correction-b:
    <<: *errxfer
    command: ["correct", "--sensor", "R2", "--instance", "b"]
    env_file: [deploy/env/common.env, deploy/env/correction.env]
    volumes:
      - correction-state:/var/lib/errxfer
    healthcheck:
      test: ["CMD", "errxfer", "alive", "correction/b"]
      interval: 15s
      timeout: 5s
      retries: 3

  tracker:
    <<: *errxfer
    command: ["track"]
    env_file: [deploy/env/common.env, deploy/env/tracker.env]
    healthcheck:
      test: ["CMD", "errxfer", "alive", "tracker"]
      interval: 15s
      timeout: 5s
      retries: 3

  viewer:
    <<: *errxfer
    command: ["view", "--serve-web", "--web-bind", "0.0.0.0", "--save", "/data/live.rrd"]
    env_file: [deploy/env/common.env, deploy/env/viewer.env]
    ports:
      - "127.0.0.1:9090:9090"
      - "127.0.0.1:9876:9876"
    volumes:
      - viewer-data:/data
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
    env_file: [deploy/env/common.env, deploy/env/simulator.env]

volumes:
  correction-state:
  viewer-data:
