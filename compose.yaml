# A swarm on three container hosts: `docker compose up` (or `docker-compose up`).
# sim runs the simulator and the Zenoh router; agents-a and agents-b are two agent
# hosts of ten robots each that reach it by its service name. README.md, "Containers".
#
# Environment variables (all optional):
#   DRHCC_DURATION    simulated seconds the held run steps for (default 30)
#   DRHCC_RECORDINGS  host folder the recording lands in (default ./recordings)
#   DRHCC_SWARM       the swarm's name (default compose)
#   DRHCC_IMAGE       the image (default drhcc; built from ./Dockerfile if missing)
#   DRHCC_USER        UID:GID the simulator writes the recording as (default 0:0, root)
version: "3.8"

x-drhcc: &drhcc
  image: ${DRHCC_IMAGE:-drhcc}
  init: true          # tini as PID 1: a Python PID 1 would ignore SIGTERM
  networks: [swarm]

services:
  sim:
    <<: *drhcc
    build: .
    # --hold: steps the whole duration, so that there is time to kill an agent host;
    # 0.0.0.0 is not loopback, so drhcc warns in one line that the swarm is not --secure
    command: >-
      sim paper-uniform-20 --listen tcp/0.0.0.0:7447 --swarm ${DRHCC_SWARM:-compose}
      --hold --duration ${DRHCC_DURATION:-30}
    user: ${DRHCC_USER:-0:0}
    stop_signal: SIGINT   # Ctrl-C: the recording is closed (summary.json needs the end)
    volumes:
      - ${DRHCC_RECORDINGS:-./recordings}:/work/recordings

  agents-a:
    <<: *drhcc
    command: agent --ids 0-9 --connect tcp/sim:7447 --swarm ${DRHCC_SWARM:-compose}
    depends_on: [sim]

  agents-b:
    <<: *drhcc
    command: agent --ids 10-19 --connect tcp/sim:7447 --swarm ${DRHCC_SWARM:-compose}
    depends_on: [sim]

networks:
  swarm:
    driver: bridge
