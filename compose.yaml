# A clinic deployment: one Zenoh router (official image) and each service in its own container,
# all built from the one Dockerfile and configured by environment. The services are Zenoh
# clients of the router; scale fusion/kinematics by adding workers (KINESTREAM_*_WORKERS/_WORKER).
# UDP broadcast from the sensor units reaches a container only on the host network, hence
# network_mode: host for ingest.
name: kinestream

x-kinestream: &kinestream
  build: .
  image: kinestream:0.1.0
  restart: unless-stopped
  depends_on: [zenoh]
  volumes:
    - ./docs/clinic.example.toml:/etc/kinestream/clinic.toml:ro
  environment: &env
    KINESTREAM_ZENOH_MODE: client
    KINESTREAM_ZENOH_CONNECT: tcp/127.0.0.1:7447
    KINESTREAM_ZENOH_LISTEN: ""

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    network_mode: host
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

  ingest:
    <<: *kinestream
    network_mode: host
    command: ["ingest", "--config", "/etc/kinestream/clinic.toml", "--port", "7700"]

  fusion-0:
    <<: *kinestream
    network_mode: host
    environment:
      <<: *env
      KINESTREAM_FUSION_WORKERS: "2"
      KINESTREAM_FUSION_WORKER: "0"
      KINESTREAM_FUSION_INSTANCE: "0"
    command: ["fusion", "--config", "/etc/kinestream/clinic.toml"]

  fusion-1:
    <<: *kinestream
    network_mode: host
    environment:
      <<: *env
      KINESTREAM_FUSION_WORKERS: "2"
      KINESTREAM_FUSION_WORKER: "1"
      KINESTREAM_FUSION_INSTANCE: "1"
    command: ["fusion", "--config", "/etc/kinestream/clinic.toml"]

  kinematics:
    <<: *kinestream
    network_mode: host
    command: ["kinematics", "--config", "/etc/kinestream/clinic.toml"]

  recorder:
    <<: *kinestream
    network_mode: host
    volumes:
      - ./docs/clinic.example.toml:/etc/kinestream/clinic.toml:ro
      - kinestream-data:/var/lib/kinestream
    command: ["recorder", "--config", "/etc/kinestream/clinic.toml", "--data-dir", "/var/lib/kinestream"]
    # Above the recorder's own 20 s grace (it closes its files first): Docker's default is 10 s.
    stop_grace_period: 30s

volumes:
  kinestream-data:
