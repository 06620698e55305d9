# Override: mutual TLS and the site's access control on every Zenoh link (docs/security.md).
#
#   .venv/bin/odvs-site init --dir docker/site --agents va1,va2,va3 --robots r1 --node-dns --ip 172.28.0.10 --ip 172.28.0.11 --ip 172.28.0.21 --ip 172.28.0.22 --ip 172.28.0.23
#   chown -R 10001 docker/site/nodes   # the image's user (uid 10001) must read its key.pem (mode 0600)
#   docker compose -f docker/compose.yaml -f docker/compose.tls.yaml up -d
#
# Every odvs process gets its node's directory (certificate, key, CA, ACL, the policy-signing
# public key) read-only at /etc/odvs/tls and listens and connects on tls/ only. Peers gossip the
# container addresses they listen on, and a TLS client checks that the address it dials is in the
# server's certificate: so the services have fixed addresses on the network `site`, and the init
# command above writes all of them into every certificate (the CA proves a site node, the
# certificate's name proves which one: the ACL is written per name). Keep docker/site/ off the
# image and out of version control: it holds the CA key. Push policies from the operator's machine
# with `odvs-agent policy push FILE --sign-key docker/site/policy_signing.key
# --tls-dir docker/site/nodes/operator --connect tls/172.28.0.10:7447` (from a host on that network).
# The odvs services are on `site` only, so each gossips one address, the one in the certificates.
# The hub is not Zenoh; it joins `site` too (the processes send to it by name) and keeps its ports; the router profile
# here stays plain TCP: a router on the site's TLS is a node of its own (docker/compose.host.yaml; docs/security.md, "Routers").

x-tls: &tls
  ODVS_ZENOH__LISTEN: tls/0.0.0.0:7447
  ODVS_ZENOH__CONNECT: ${ODVS_CONNECT:-tls/172.28.0.10:7447}
  ODVS_ZENOH__TLS_DIR: /etc/odvs/tls

services:
  world:
    environment:
      ODVS_ZENOH__LISTEN: tls/0.0.0.0:7447
      ODVS_ZENOH__TLS_DIR: /etc/odvs/tls
    volumes:
      - ./site/nodes/world:/etc/odvs/tls:ro
    networks:
      site:
        ipv4_address: 172.28.0.10

  bridge:
    environment: *tls
    volumes:
      - ./site/nodes/bridge-r1:/etc/odvs/tls:ro
    networks:
      site:
        ipv4_address: 172.28.0.11

  va1:
    environment: *tls
    volumes:
      - ./site/nodes/va1:/etc/odvs/tls:ro
    networks:
      site:
        ipv4_address: 172.28.0.21

  va2:
    environment: *tls
    volumes:
      - ./site/nodes/va2:/etc/odvs/tls:ro
    networks:
      site:
        ipv4_address: 172.28.0.22

  va3:
    environment: *tls
    volumes:
      - ./site/nodes/va3:/etc/odvs/tls:ro
    networks:
      site:
        ipv4_address: 172.28.0.23

  hub:
    networks: [default, site]   # the processes reach it by name on `site`; viewers on its ports

networks:
  site:
    ipam:
      config:
        - subnet: 172.28.0.0/24
