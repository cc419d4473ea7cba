# A clinic deployment: one Zenoh router (official image) and each service in its own container,
# all built from the one Dockerfile and configured by environment. Secure by default:
# - the router speaks mutual TLS only and applies docs/zenoh/router-acl.example.json5 (one role
#   per service, default deny); it is on the compose network, published on this host's loopback
#   only (for ingest, below). KINESTREAM_ROUTER_PUBLISH=0.0.0.0 publishes it to the LAN, for
#   services or operator tools on other hosts;
# - every service shows its own role's certificate (./secrets, made by
#   `docs/zenoh/make-certs.sh secrets clinic-a zenoh localhost`; docs/deployment.md) and checks
#   the router's against the clinic's CA. Compose refuses to start without these files.
# UDP broadcast from the sensor units reaches a container only on the host network, hence
# network_mode: host for ingest (its UDP port is the one thing open to the clinic's LAN).
# Scale fusion/kinematics by adding workers (KINESTREAM_*_WORKERS/_WORKER).
name: kinestream

x-kinestream: &kinestream
  build: .
  image: kinestream:0.1.0
  restart: unless-stopped
  depends_on: [zenoh]
  volumes:
    - ./docs/clinic.example.toml:/etc/kinestream/clinic.toml:ro
    - ./docs/zenoh/client.example.json5:/etc/kinestream/client.json5:ro
  environment: &env
    KINESTREAM_ZENOH_MODE: client
    KINESTREAM_ZENOH_CONNECT: tls/zenoh:7447
    KINESTREAM_ZENOH_LISTEN: ""
    KINESTREAM_ZENOH_CONFIG_FILE: /etc/kinestream/client.json5

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--config", "/etc/kinestream/router.json5"]
    volumes:
      - ./docs/zenoh/router-acl.example.json5:/etc/kinestream/router.json5:ro
    secrets:
      - { source: ca, target: /etc/kinestream/tls/ca.pem }
      - { source: router-cert, target: /etc/kinestream/tls/router.pem }
      - { source: router-key, target: /etc/kinestream/tls/router-key.pem }
    ports:
      - "${KINESTREAM_ROUTER_PUBLISH:-127.0.0.1}:7447:7447"

  ingest:
    <<: *kinestream
    network_mode: host
    environment:
      <<: *env
      KINESTREAM_ZENOH_CONNECT: tls/localhost:7447  # the router's port on this host's loopback
    secrets:
      - { source: ca, target: /etc/kinestream/tls/ca.pem }
      - { source: ingest-cert, target: /etc/kinestream/tls/client.pem }
      - { source: ingest-key, target: /etc/kinestream/tls/client-key.pem }
    command: ["ingest", "--config", "/etc/kinestream/clinic.toml", "--port", "7700"]

  fusion-0:
    <<: *kinestream
    environment:
      <<: *env
      KINESTREAM_FUSION_WORKERS: "2"
      KINESTREAM_FUSION_WORKER: "0"
      KINESTREAM_FUSION_INSTANCE: "0"
    secrets: &fusion-secrets
      - { source: ca, target: /etc/kinestream/tls/ca.pem }
      - { source: fusion-cert, target: /etc/kinestream/tls/client.pem }
      - { source: fusion-key, target: /etc/kinestream/tls/client-key.pem }
    command: ["fusion", "--config", "/etc/kinestream/clinic.toml"]

  fusion-1:
    <<: *kinestream
    environment:
      <<: *env
      KINESTREAM_FUSION_WORKERS: "2"
      KINESTREAM_FUSION_WORKER: "1"
      KINESTREAM_FUSION_INSTANCE: "1"
    secrets: *fusion-secrets
    command: ["fusion", "--config", "/etc/kinestream/clinic.toml"]

  kinematics:
    <<: *kinestream
    secrets:
      - { source: ca, target: /etc/kinestream/tls/ca.pem }
      - { source: kinematics-cert, target: /etc/kinestream/tls/client.pem }
      - { source: kinematics-key, target: /etc/kinestream/tls/client-key.pem }
    command: ["kinematics", "--config", "/etc/kinestream/clinic.toml"]

  recorder:
    <<: *kinestream
    volumes:
      - ./docs/clinic.example.toml:/etc/kinestream/clinic.toml:ro
      - ./docs/zenoh/client.example.json5:/etc/kinestream/client.json5:ro
      - kinestream-data:/var/lib/kinestream
    secrets:
      - { source: ca, target: /etc/kinestream/tls/ca.pem }
      - { source: recorder-cert, target: /etc/kinestream/tls/client.pem }
      - { source: recorder-key, target: /etc/kinestream/tls/client-key.pem }
    command: ["recorder", "--config", "/etc/kinestream/clinic.toml", "--data-dir", "/var/lib/kinestream"]
    # Above the recorder's own 20 s grace (it closes its files first): Docker's default is 10 s.
    stop_grace_period: 30s

# The layout docs/zenoh/make-certs.sh writes. The private keys must be readable by the image's
# user (uid 10001, Dockerfile): `chown 10001 secrets/*/client-key.pem`.
secrets:
  ca: { file: ./secrets/ca.pem }
  router-cert: { file: ./secrets/router.pem }
  router-key: { file: ./secrets/router-key.pem }
  ingest-cert: { file: ./secrets/ingest/client.pem }
  ingest-key: { file: ./secrets/ingest/client-key.pem }
  fusion-cert: { file: ./secrets/fusion/client.pem }
  fusion-key: { file: ./secrets/fusion/client-key.pem }
  kinematics-cert: { file: ./secrets/kinematics/client.pem }
  kinematics-key: { file: ./secrets/kinematics/client-key.pem }
  recorder-cert: { file: ./secrets/recorder/client.pem }
  recorder-key: { file: ./secrets/recorder/client-key.pem }

volumes:
  kinestream-data:
