# vmnav distributed: one container per service plus a Zenoh router.
#
#   docker compose up                 # runs the toy demo as run "compose"
#   VMNAV_RUN_ID=trial7 docker compose up
#   docker compose --profile drive up # the AUV: sim + guidance/control, launched by `vmnav drive`
#
# The launcher only coordinates (--attach); every service joins the router through
# deploy/zenoh-peer.json5. The recorder writes ./recordings/<run id>.mcap on the host.
# Containers share the router's IPC namespace so Zenoh's shared-memory transport works.

x-vmnav: &vmnav
  image: vmnav:0.1.0
  build: .
  depends_on: [zenoh]
  ipc: "service:zenoh"
  environment:
    OMP_NUM_THREADS: "1"
  volumes:
    - ./deploy/zenoh-peer.json5:/etc/vmnav/zenoh.json5:ro
    - ./recordings:/app/recordings

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    ipc: shareable
    shm_size: "512mb"
    ports:
      - "127.0.0.1:7447:7447"
    volumes:
      - ./deploy/zenoh-router.json5:/etc/zenoh/router.json5:ro

  launcher:
    <<: *vmnav
    command: ["vmnav", "demo", "--attach", "--run-id", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5",
              "--record", "recordings/${VMNAV_RUN_ID:-compose}.mcap"]

  toy-plant:
    <<: *vmnav
    command: ["vmnav", "service", "toy-plant", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  toy-controller:
    <<: *vmnav
    command: ["vmnav", "service", "toy-controller", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  recorder:
    <<: *vmnav
    command: ["vmnav", "service", "recorder", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  # the AUV (docker compose --profile drive up): sim, guidance/control and the recorder above
  drive-launcher:
    <<: *vmnav
    profiles: [drive]
    command: ["vmnav", "drive", "marina", "--attach", "--run-id", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5",
              "--record", "recordings/${VMNAV_RUN_ID:-compose}.mcap"]

  sim:
    <<: *vmnav
    profiles: [drive]
    command: ["vmnav", "service", "sim", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  control:
    <<: *vmnav
    profiles: [drive]
    command: ["vmnav", "service", "control", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]
