# vmnav distributed: one container per service plus a Zenoh router.
#
#   docker compose up                 # runs the toy demo as run "compose"
#   VMNAV_RUN_ID=trial7 docker compose up
#   docker compose --profile drive up # the AUV: sim + mission + guidance/control, launched by
#                                     # `vmnav drive`
#   docker compose --profile mission up
#                                     # a mission (sim, slam, mapper, mission, planner, control)
#                                     # on the prior ./recordings/explore-marina-0.mcap (make it
#                                     # first with `vmnav explore marina`), launched by
#                                     # `vmnav mission`
#   docker compose --profile dask up --scale dask-worker=4
#                                     # a Dask cluster for `vmnav experiment run OUT_DIR
#                                     # --scheduler tcp://127.0.0.1:8786` on the host (the
#                                     # workers get worlds and priors as bytes: no volume)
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

  # the AUV (docker compose --profile drive up): sim, mission, guidance/control and the recorder
  drive-launcher:
    <<: *vmnav
    profiles: [drive]
    command: ["vmnav", "drive", "marina", "--attach", "--run-id", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5",
              "--record", "recordings/${VMNAV_RUN_ID:-compose}.mcap"]

  sim:
    <<: *vmnav
    profiles: [drive, mission]
    command: ["vmnav", "service", "sim", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  control:
    <<: *vmnav
    profiles: [drive, mission]
    command: ["vmnav", "service", "control", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  mission:
    <<: *vmnav
    profiles: [drive, mission]
    command: ["vmnav", "service", "mission", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  # a mission (docker compose --profile mission up): the services below, sim, mission, control,
  # recorder
  mission-launcher:
    <<: *vmnav
    profiles: [mission]
    command: ["vmnav", "mission", "marina", "--goal", "${VMNAV_GOAL:-1}",
              "--planner", "${VMNAV_PLANNER:-vm}", "--attach",
              "--run-id", "${VMNAV_RUN_ID:-compose}", "--zenoh-config", "/etc/vmnav/zenoh.json5",
              "--prior", "recordings/explore-marina-0.mcap",
              "--record", "recordings/${VMNAV_RUN_ID:-compose}.mcap"]

  slam:
    <<: *vmnav
    profiles: [mission]
    command: ["vmnav", "service", "slam", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  mapper:
    <<: *vmnav
    profiles: [mission]
    command: ["vmnav", "service", "mapper", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  planner:
    <<: *vmnav
    profiles: [mission]
    command: ["vmnav", "service", "planner", "--namespace", "${VMNAV_RUN_ID:-compose}",
              "--zenoh-config", "/etc/vmnav/zenoh.json5"]

  # a Dask cluster (docker compose --profile dask up): one single-threaded worker per container;
  # the client, `vmnav experiment run --scheduler tcp://127.0.0.1:8786`, runs on the host
  dask-scheduler:
    image: vmnav:0.1.0
    build: .
    profiles: [dask]
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    ports:
      - "127.0.0.1:8786:8786"

  dask-worker:
    image: vmnav:0.1.0
    profiles: [dask]
    depends_on: [dask-scheduler]
    environment:
      OMP_NUM_THREADS: "1"
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1", "--nworkers", "1",
              "--no-dashboard"]
    deploy:
      replicas: 2
