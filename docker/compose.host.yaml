# Override for a LAN of machines: host networking for the odvs processes.
#
#   docker compose -f docker/compose.yaml -f docker/compose.host.yaml up -d --no-deps va2
#
# Each machine runs its own service(s) only (--no-deps), in the host's network namespace: the
# process listens on the machine's LAN address, so the endpoints it gossips are the ones other
# machines reach, and multicast scouting can work (it cannot through a Docker bridge network).
# Set per machine, in docker/.env (compose reads it) or the shell:
#   ODVS_HOST_IP    this machine's LAN address (default 127.0.0.1: every service on this one host)
#   ODVS_CONNECT    the seeds: any running process or router, e.g. tcp/192.168.10.11:7447
#   ODVS_MULTICAST  true: the agents also scout by multicast (name the interface in agent.toml)
# Each service keeps the port of docs/commands.md's "one process per machine" example (world 7447, bridge
# 7448, va1-va3 7449-7451), so several of them may share a host. The hub and the router keep
# their bridge network and published ports. docs/deployment.md, "The Docker way".
#
# The router (profile "router") runs on mutual TLS with the site's ACL: a router on a LAN is a
# door to every process it is linked to. It needs a node of its own in the site authority, whose
# certificate names the address the others dial (this host's LAN address), made on the operator's
# machine with
#   .venv/bin/odvs-site issue router --role router --ip <this host's LAN address> --dir docker/site
# which also writes its zenohd configuration, nodes/router/router.json5 (the site ACL inline, so
# `odvs-site acl` or `issue` rewrite it with every change of the ACL). Processes and other routers
# reach it on tls/<this host>:${ODVS_ROUTER_PORT:-7447} with their own node directories
# (--tls-dir); another site's router goes at the end of `command`: "-e", "tls/<its address>:7447".
# docs/security.md, "Routers".

services:
  world:
    network_mode: host
    environment:
      ODVS_ZENOH__LISTEN: tcp/${ODVS_HOST_IP:-127.0.0.1}:7447

  bridge:
    network_mode: host
    environment:
      ODVS_ZENOH__LISTEN: tcp/${ODVS_HOST_IP:-127.0.0.1}:7448
      ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tcp/127.0.0.1:7447}

  va1:
    network_mode: host
    environment:
      ODVS_ZENOH__LISTEN: tcp/${ODVS_HOST_IP:-127.0.0.1}:7449
      ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tcp/127.0.0.1:7447}
      ODVS_ZENOH__MULTICAST: ${ODVS_MULTICAST:-false}

  va2:
    network_mode: host
    environment:
      ODVS_ZENOH__LISTEN: tcp/${ODVS_HOST_IP:-127.0.0.1}:7450
      ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tcp/127.0.0.1:7447}
      ODVS_ZENOH__MULTICAST: ${ODVS_MULTICAST:-false}

  va3:
    network_mode: host
    environment:
      ODVS_ZENOH__LISTEN: tcp/${ODVS_HOST_IP:-127.0.0.1}:7451
      ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tcp/127.0.0.1:7447}
      ODVS_ZENOH__MULTICAST: ${ODVS_MULTICAST:-false}

  router:
    command: ["-c", "/etc/zenoh/tls/router.json5"]
    volumes:
      - ./site/nodes/router:/etc/zenoh/tls:ro
