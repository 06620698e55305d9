# odvs with Docker Compose: one service per camera machine (va1, va2, va3), the robot's bridge, the
# simulated world, and two optional services: a Rerun hub (profile "hub") and a Zenoh router from
# the upstream eclipse/zenoh image (profile "router"). docs/deployment.md explains every choice.
#
# On one host (the simulated site, as `make demo` but in containers, in real time):
#   docker compose -f docker/compose.yaml up --build              # world, bridge, va1-va3
#   docker compose -f docker/compose.yaml --profile hub up -d     # ... and a hub on :9876 / :9090
#   docker compose -f docker/compose.yaml exec va1 odvs-agent status --connect tcp/world:7447
#   docker compose -f docker/compose.yaml down                    # state volumes survive; -v removes them
#
# Networking here: the services share one bridge network, each container listens on
# tcp/0.0.0.0:7447 at its own address and joins the world by its service name (tcp/world:7447);
# Zenoh gossip then links every pair directly. Multicast scouting does not cross a Docker bridge
# network, so it stays off and every endpoint is explicit.
#
# On a LAN of camera machines, each machine runs only its own service with host networking:
#   docker compose -f docker/compose.yaml -f docker/compose.host.yaml up -d --no-deps va2
# with that machine's addresses in docker/.env (docs/deployment.md, "The Docker way").

name: odvs

x-odvs: &odvs
  image: ${ODVS_IMAGE:-odvs:0.1.0}
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true                 # a tiny init as PID 1 reaps children (the hub's viewer binary)
  restart: unless-stopped
  stop_grace_period: 20s     # SIGTERM: an agent releases the robot and saves its table first
  logging:
    driver: json-file
    options:
      max-size: 10m
      max-file: "3"

# The site's clock and viewer, one block per process kind (each reads its own section's keys:
# ODVS_<SECTION>__<KEY> is section.key of its configuration, docs/configuration.md); a service adds
# its role and identity. ODVS_TIME_SCALE, ODVS_RERUN and ODVS_RERUN_ID are compose's own variables.
x-agent-env: &agent-env
  ODVS_AGENT__TIME_SCALE: ${ODVS_TIME_SCALE:-1}
  ODVS_AGENT__RERUN: ${ODVS_RERUN:-off}     # with the hub: connect:rerun+http://hub:9876/proxy
  ODVS_AGENT__RERUN_ID: ${ODVS_RERUN_ID:-odvs}
x-bridge-env: &bridge-env
  ODVS_BRIDGE__TIME_SCALE: ${ODVS_TIME_SCALE:-1}
  ODVS_BRIDGE__RERUN: ${ODVS_RERUN:-off}
  ODVS_BRIDGE__RERUN_ID: ${ODVS_RERUN_ID:-odvs}
x-world-env: &world-env
  ODVS_SIM__TIME_SCALE: ${ODVS_TIME_SCALE:-1}
  ODVS_SIM__RERUN: ${ODVS_RERUN:-off}
  ODVS_SIM__RERUN_ID: ${ODVS_RERUN_ID:-odvs}

services:
  # The simulated world: plays the three cameras and the robot's platform. A real site has none.
  world:
    <<: *odvs
    environment:
      <<: *world-env
      ODVS_ROLE: world
      ODVS_ZENOH__LISTEN: tcp/0.0.0.0:7447
      # ODVS_SIM__WORLD: /etc/odvs/world.toml   # a world file of your own; default: the demo world
    volumes:
      - ./config:/etc/odvs:ro

  # The robot's bridge: the only process that drives r1 (lease, watchdog, limits, e-stop).
  bridge:
    <<: *odvs
    environment:
      <<: *bridge-env
      ODVS_ROLE: bridge
      ODVS_BRIDGE__ROBOT: r1
      ODVS_CONFIG: /etc/odvs/bridge.toml
      ODVS_ZENOH__LISTEN: tcp/0.0.0.0:7447
      ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tcp/world:7447}
    volumes:
      - ./config:/etc/odvs:ro
      - bridge-state:/var/lib/odvs   # r1.epoch.json: epochs never go back, across restarts

  # One Vision Agent per camera machine. va1 brings the trained policy; va2 and va3 adopt it.
  va1:
    <<: *odvs
    environment:
      <<: *agent-env
      ODVS_ROLE: agent
      ODVS_AGENT__ID: va1
      ODVS_CONFIG: /etc/odvs/agent.toml
      ODVS_AGENT__POLICY: /opt/odvs/share/first_agent_best.npz
      ODVS_ZENOH__LISTEN: tcp/0.0.0.0:7447
      ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tcp/world:7447}
    volumes:
      - ./config:/etc/odvs:ro
      - va1-state:/var/lib/odvs     # va1/policy.npz: the agent's own table, restored on restart

  va2:
    <<: *odvs
    environment:
      <<: *agent-env
      ODVS_ROLE: agent
      ODVS_AGENT__ID: va2
      ODVS_CONFIG: /etc/odvs/agent.toml
      ODVS_ZENOH__LISTEN: tcp/0.0.0.0:7447
      ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tcp/world:7447}
    volumes:
      - ./config:/etc/odvs:ro
      - va2-state:/var/lib/odvs

  va3:
    <<: *odvs
    environment:
      <<: *agent-env
      ODVS_ROLE: agent
      ODVS_AGENT__ID: va3
      ODVS_CONFIG: /etc/odvs/agent.toml
      ODVS_ZENOH__LISTEN: tcp/0.0.0.0:7447
      ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tcp/world:7447}
    volumes:
      - ./config:/etc/odvs:ro
      - va3-state:/var/lib/odvs

  # A Rerun hub for watching: processes send to it (ODVS_RERUN=connect:rerun+http://hub:9876/proxy in .env),
  # viewers open http://<this host>:9090 or `rerun --connect rerun+http://<this host>:9876/proxy`.
  hub:
    <<: *odvs
    profiles: [hub]
    environment:
      ODVS_ROLE: hub
      ODVS_HUB__BIND: 0.0.0.0
      ODVS_HUB__HOST: ${ODVS_HUB_HOST:-localhost}   # the name viewers use for this host
      ODVS_HUB__RERUN_ID: ${ODVS_RERUN_ID:-odvs}
      # On a real site (no world sends the layout): ODVS_HUB__AGENTS: va1,va2,va3
    ports:
      - "9876:9876"
      - "9090:9090"

  # An optional Zenoh router, for sites that span networks (docs/deployment.md). Add
  # tcp/router:7447 to ODVS_CONNECT to route through it; its port is published for other sites.
  router:
    image: eclipse/zenoh:1.10.2        # the zenohd matching eclipse-zenoh 1.10.2 of pyproject.toml
    profiles: [router]
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    environment:
      RUST_LOG: ${RUST_LOG:-info}
    volumes:
      - ./config/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${ODVS_ROUTER_PORT:-7447}:7447/tcp"   # another port when a world listens on 7447 of this host

volumes:
  bridge-state:
  va1-state:
  va2-state:
  va3-state:
