# Stillpoint behind a zenoh router.   docs/DEPLOY.md explains every setting.
#
#   stillpoint keygen --out deploy/secrets        # API keys + zenoh credentials (0600 files)
#   set -a; . deploy/secrets/keys.env; set +a     # STILLPOINT_API_KEY, STILLPOINT_VIEWER_KEY
#   docker compose -f deploy/docker-compose.yml up -d                   # router + service
#   docker compose -f deploy/docker-compose.yml --profile demo up -d    # + synthetic drone feed
#
# Cameras and viewers connect to the router on tcp/<host>:7447 with their zenoh user and
# password (the router refuses any other session, and its access control lets cameras
# put only stillpoint/*/raw); the REST API is on :8000 and needs a key for every call
# but /health.
name: stillpoint

services:
  zenoh:
    # The router; its version matches the Python binding (eclipse-zenoh==1.10.2).
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    secrets:
      - zenoh_users # user:password dictionary of transport/auth/usrpwd
    environment:
      RUST_LOG: info
    ports:
      - "7447:7447/tcp" # zenoh sessions (the REST plugin is not loaded, nothing on 8000)

  stillpoint:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: stillpoint:0.1.0
    init: true
    restart: unless-stopped
    depends_on:
      zenoh:
        condition: service_started
    environment:
      # zenoh: a client of the router. Multicast does not cross the Docker bridge, so the
      # router is named explicitly; timeout -1 keeps retrying until it is up.
      STILLPOINT_ZENOH_MODE: client
      STILLPOINT_ZENOH_CONNECT: tcp/zenoh:7447
      STILLPOINT_ZENOH_LISTEN: ""
      STILLPOINT_ZENOH_MULTICAST_SCOUTING: "false"
      STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS: "-1"
      STILLPOINT_ZENOH_USER: stillpoint
      STILLPOINT_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_stillpoint_password
      # REST API: on every interface, so every read needs a key (viewer or operator)
      STILLPOINT_API_HOST: 0.0.0.0
      STILLPOINT_API_PORT: "8000"
      STILLPOINT_API_KEY: ${STILLPOINT_API_KEY:?run stillpoint keygen --out deploy/secrets and load keys.env}
      STILLPOINT_VIEWER_KEY: ${STILLPOINT_VIEWER_KEY:-}
      # feeds
      STILLPOINT_STATE_FILE: /var/lib/stillpoint/state.json
      STILLPOINT_FEEDS_FILE: /etc/stillpoint/feeds.yaml
      STILLPOINT_LOG_LEVEL: ${STILLPOINT_LOG_LEVEL:-INFO}
    volumes:
      - state:/var/lib/stillpoint
      - ./feeds.yaml:/etc/stillpoint/feeds.yaml:ro
    secrets:
      - zenoh_stillpoint_password
    ports:
      - "8000:8000"
    healthcheck:
      # /health answers 503 (urlopen raises) when no router is reachable or a feed failed
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=2)"
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s

  publisher:
    # A synthetic hovering-drone clip at 25 fps on stillpoint/demo/raw (profile `demo`).
    profiles: ["demo"]
    image: stillpoint:0.1.0
    init: true
    restart: on-failure
    depends_on:
      stillpoint:
        condition: service_healthy
    entrypoint: ["python", "-m", "clients.publisher"]
    command:
      - synthetic:calm
      - --size=1280x720
      - --fps=25
      - --loop
      - --key=stillpoint/demo/raw
      - --mode=client
      - --connect=tcp/zenoh:7447
      - --zenoh-user=camera
      - --zenoh-password-file=/run/secrets/zenoh_camera_password
    secrets:
      - zenoh_camera_password

volumes:
  state: {}

# Written by `stillpoint keygen --out deploy/secrets` (never committed: .gitignore).
secrets:
  zenoh_users:
    file: ./secrets/zenoh_users
  zenoh_stillpoint_password:
    file: ./secrets/zenoh_stillpoint_password
  zenoh_camera_password:
    file: ./secrets/zenoh_camera_password
