# The hopper stack as containers: one service per process, plus the zenoh router.
#
# Multicast scouting does not work between containers (and is off in every hopper config anyway),
# so every endpoint is explicit: the router listens on port 7447 of its container and every other
# service connects to tcp/router:7447 (the compose service name is the host name).
# Start the simulated stack:  docker compose up   (as `hopper run`: robot sim_tuned; sim, bridge and controller in
# lockstep on the sim's clock)
# On hardware (no sim; the bridge and controller on the wall clock, the CAN adapter passed into motor_bridge):
#   docker compose up --scale sim=0 router recorder planner estimator
#   docker compose run controller hopper-controller --connect tcp/router:7447 --time-mode realtime
#   docker compose run motor_bridge hopper-motor-bridge --connect tcp/router:7447 --time-mode realtime \
#       --set servos.interface=socketcan --set servos.channel=can0
# tests/test_compose.py checks that every command is a console script of this package and that the
# endpoints agree (no docker engine is needed for that).

x-hopper: &hopper
  image: hopper:0.1.0
  build:
    context: .
    dockerfile_inline: |
      FROM python:3.11-slim
      WORKDIR /app
      COPY . /app
      RUN pip install --no-cache-dir /app
  working_dir: /app
  stop_signal: SIGTERM
  stop_grace_period: 10s
  restart: "no"
  depends_on: [router]

services:
  router:
    <<: *hopper
    depends_on: []
    command: ["hopper-router", "--listen", "tcp/0.0.0.0:7447"]   # all interfaces of the router's own container

  recorder:
    <<: *hopper
    command: ["hopper-recorder", "--connect", "tcp/router:7447", "-o", "/app/runs/compose.mcap"]
    volumes: ["./runs:/app/runs"]

  planner:
    <<: *hopper
    command: ["hopper-planner", "--connect", "tcp/router:7447", "--robot", "sim_tuned", "--course", "seed_parkour"]

  estimator:
    <<: *hopper
    command: ["hopper-estimator", "--connect", "tcp/router:7447", "--robot", "sim_tuned"]

  controller:
    <<: *hopper
    command: ["hopper-controller", "--connect", "tcp/router:7447", "--robot", "sim_tuned", "--time-mode", "lockstep"]

  sim:
    <<: *hopper
    command: ["hopper-sim", "--connect", "tcp/router:7447", "--robot", "sim_tuned", "--course", "seed_parkour"]

  motor_bridge:
    <<: *hopper
    command: ["hopper-motor-bridge", "--connect", "tcp/router:7447", "--robot", "sim_tuned", "--time-mode", "lockstep"]
