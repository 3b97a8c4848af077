# Stillpoint as a cluster (docs/DEPLOY.md, "Cluster"): two zenoh routers in a mesh,
# two control planes (REST API, dashboard, one shared feed registry) and a scalable
# worker service.
#
#   stillpoint keygen --out deploy/secrets
#   set -a; . deploy/secrets/keys.env; set +a
#   export STILLPOINT_ZENOH_ROUTER_PASSWORD=$(cat deploy/secrets/zenoh_router_password)
#   docker compose -f deploy/docker-compose.cluster.yml up -d --scale worker=3
#
# Every process connects to both routers (a zenoh client uses one and moves to the other
# when it dies). Workers announce themselves with liveliness tokens; each feed runs on
# exactly one live worker (rendezvous hashing), and moves with its registration state
# when that worker dies. Not run in CI (no Docker engine there): the same topology on
# loopback is tests/cluster/test_cluster_e2e.py.
name: stillpoint-cluster

x-zenoh-client: &zenoh-client
  STILLPOINT_ZENOH_MODE: client
  STILLPOINT_ZENOH_CONNECT: tcp/zenoh1:7447,tcp/zenoh2:7447
  STILLPOINT_ZENOH_LISTEN: ""
  STILLPOINT_ZENOH_MULTICAST_SCOUTING: "false"
  STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS: "-1"
  STILLPOINT_ZENOH_USER: stillpoint
  STILLPOINT_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_stillpoint_password
  STILLPOINT_LOG_LEVEL: ${STILLPOINT_LOG_LEVEL:-INFO}

services:
  zenoh1:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    command:
      - -c
      - /etc/zenoh/router.json5
      - --cfg=transport/auth/usrpwd/user:"router"
      - --cfg=transport/auth/usrpwd/password:"${STILLPOINT_ZENOH_ROUTER_PASSWORD:?export it from deploy/secrets/zenoh_router_password}"
    volumes:
      - ./zenoh-router-cluster.json5:/etc/zenoh/router.json5:ro
    # its mesh identity (mutual TLS, deploy/zenoh-router-cluster.json5): certificate CN zenoh1
    secrets:
      - zenoh_users
      - { source: mesh_ca, target: mesh_ca.pem }
      - { source: zenoh1_cert, target: router.pem }
      - { source: zenoh1_key, target: router.key }
    ports: ["7447:7447/tcp"]

  zenoh2:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    command:
      - -c
      - /etc/zenoh/router.json5
      # the mesh link: mutual TLS to zenoh1's mesh port (zenoh1 checks its certificate)
      - -e
      - tls/zenoh1:7448
      # zenoh1's user/password check, as for every session
      - --cfg=transport/auth/usrpwd/user:"router"
      - --cfg=transport/auth/usrpwd/password:"${STILLPOINT_ZENOH_ROUTER_PASSWORD:?export it from deploy/secrets/zenoh_router_password}"
    volumes:
      - ./zenoh-router-cluster.json5:/etc/zenoh/router.json5:ro
    # its mesh identity: certificate CN zenoh2
    secrets:
      - zenoh_users
      - { source: mesh_ca, target: mesh_ca.pem }
      - { source: zenoh2_cert, target: router.pem }
      - { source: zenoh2_key, target: router.key }
    ports: ["7448:7447/tcp"]

  control:
    # the control plane: REST API + registry; runs no feed itself (no local workers)
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: stillpoint:0.1.0
    init: true
    restart: unless-stopped
    depends_on: [zenoh1, zenoh2]
    environment:
      <<: *zenoh-client
      STILLPOINT_WORKERS: "1" # > 0: control plane; the workers are the `worker` service
      STILLPOINT_LOCAL_WORKERS: "false"
      STILLPOINT_API_HOST: 0.0.0.0
      STILLPOINT_API_PORT: "8000"
      STILLPOINT_API_KEY: ${STILLPOINT_API_KEY:?run stillpoint keygen --out deploy/secrets and load keys.env}
      STILLPOINT_VIEWER_KEY: ${STILLPOINT_VIEWER_KEY:-}
      STILLPOINT_STATE_FILE: /var/lib/stillpoint/state.json
      STILLPOINT_FEEDS_FILE: /etc/stillpoint/feeds.yaml
    volumes:
      - state:/var/lib/stillpoint
      - ./feeds.yaml:/etc/stillpoint/feeds.yaml:ro
    secrets: [zenoh_stillpoint_password]
    ports: ["8000:8000"]

  control2:
    # a second control plane: the same registry (entries shared over zenoh, its own
    # state file), the API on :8001; either may die
    image: stillpoint:0.1.0
    init: true
    restart: unless-stopped
    depends_on: [zenoh1, zenoh2, control]
    environment:
      <<: *zenoh-client
      STILLPOINT_WORKERS: "1"
      STILLPOINT_LOCAL_WORKERS: "false"
      STILLPOINT_API_HOST: 0.0.0.0
      STILLPOINT_API_PORT: "8000"
      STILLPOINT_API_KEY: ${STILLPOINT_API_KEY:?run stillpoint keygen --out deploy/secrets and load keys.env}
      STILLPOINT_VIEWER_KEY: ${STILLPOINT_VIEWER_KEY:-}
      STILLPOINT_STATE_FILE: /var/lib/stillpoint/state.json
      STILLPOINT_FEEDS_FILE: /etc/stillpoint/feeds.yaml
    volumes:
      - state2:/var/lib/stillpoint
      - ./feeds.yaml:/etc/stillpoint/feeds.yaml:ro
    secrets: [zenoh_stillpoint_password]
    ports: ["8001:8000"]

  worker:
    # feed engines; scale with `--scale worker=N` (about one per core, docs/DEPLOY.md)
    image: stillpoint:0.1.0
    init: true
    restart: unless-stopped
    depends_on: [zenoh1, zenoh2, control]
    entrypoint: ["stillpoint", "worker"]
    healthcheck:
      disable: true # the image's check asks the REST API, which a worker does not serve
    environment:
      <<: *zenoh-client
    secrets: [zenoh_stillpoint_password]

volumes:
  state: {}
  state2: {}

secrets:
  zenoh_users:
    file: ./secrets/zenoh_users
  mesh_ca:
    file: ./secrets/mesh_ca.pem
  zenoh1_cert:
    file: ./secrets/zenoh1.pem
  zenoh1_key:
    file: ./secrets/zenoh1.key
  zenoh2_cert:
    file: ./secrets/zenoh2.pem
  zenoh2_key:
    file: ./secrets/zenoh2.key
  zenoh_stillpoint_password:
    file: ./secrets/zenoh_stillpoint_password
