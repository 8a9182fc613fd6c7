# The hopper stack as containers: one service per process, plus the zenoh router.
#
# Multicast scouting does not work between containers (and is off in every hopper config anyway),
# so every endpoint is explicit: the router listens on port 7447 of its container and every other
# service connects to tls/router:7447 (the compose service name is the host name, and a name of the
# router's TLS certificate).
#
# The bus is secure (docs/security.md): make the deployment's credentials first, outside the repo:
#   hopper security init && export HOPPER_SECURITY_DIR=~/.config/hopper/security   (or --dir DIR)
# Each container gets only its own password (a compose secret at /run/secrets/<role>.password) and the
# CA; the router also gets its dictionary and TLS key.  Each logs in as its role ($HOPPER_ZENOH_USER).
# Start the simulated stack:  docker compose up   (as `hopper run`: robot sim_rt; sim, bridge and controller in
# lockstep on the sim's clock; arm the bridge with `hopper arm --connect tls/localhost:7447` from the host)
# On hardware (no sim; the bridge and controller on the wall clock, the CAN adapter passed into motor_bridge):
#   docker compose up --scale sim=0 router recorder planner estimator
#   docker compose run controller hopper-controller --connect tls/router:7447 --time-mode realtime
#   docker compose run motor_bridge hopper-motor-bridge --connect tls/router:7447 --time-mode realtime \
#       --set servos.interface=socketcan --set servos.channel=can0
# tests/test_compose.py checks that every command is a console script of this package, that the
# endpoints agree and that each service has exactly its own credentials (no docker engine is needed for that).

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
  environment: &bus
    HOPPER_SECURITY_DIR: /run/secrets

services:
  router:
    <<: *hopper
    depends_on: []
    command: ["hopper-router", "--listen", "tls/0.0.0.0:7447"]   # all interfaces of the router's own container
    environment: {<<: *bus, HOPPER_ZENOH_USER: router}
    secrets: [{source: router_password, target: router.password}, {source: router_users, target: router.users},
              {source: ca, target: ca.pem}, {source: router_key, target: router.key},
              {source: router_cert, target: router.pem}]

  recorder:
    <<: *hopper
    command: ["hopper-recorder", "--connect", "tls/router:7447", "-o", "/app/runs/compose.mcap"]
    volumes: ["./runs:/app/runs"]
    environment: {<<: *bus, HOPPER_ZENOH_USER: recorder}
    secrets: [{source: recorder_password, target: recorder.password}, {source: ca, target: ca.pem}]

  planner:
    <<: *hopper
    command: ["hopper-planner", "--connect", "tls/router:7447", "--robot", "sim_rt", "--course", "seed_parkour"]
    environment: {<<: *bus, HOPPER_ZENOH_USER: planner}
    secrets: [{source: planner_password, target: planner.password}, {source: ca, target: ca.pem}]

  estimator:
    <<: *hopper
    command: ["hopper-estimator", "--connect", "tls/router:7447", "--robot", "sim_rt", "--time-mode", "lockstep"]
    environment: {<<: *bus, HOPPER_ZENOH_USER: estimator}
    secrets: [{source: estimator_password, target: estimator.password}, {source: ca, target: ca.pem}]

  controller:
    <<: *hopper
    command: ["hopper-controller", "--connect", "tls/router:7447", "--robot", "sim_rt", "--time-mode", "lockstep"]
    environment: {<<: *bus, HOPPER_ZENOH_USER: controller}
    secrets: [{source: controller_password, target: controller.password}, {source: ca, target: ca.pem}]

  sim:
    <<: *hopper
    command: ["hopper-sim", "--connect", "tls/router:7447", "--robot", "sim_rt", "--course", "seed_parkour"]
    environment: {<<: *bus, HOPPER_ZENOH_USER: sim}
    secrets: [{source: sim_password, target: sim.password}, {source: ca, target: ca.pem}]

  motor_bridge:
    <<: *hopper
    command: ["hopper-motor-bridge", "--connect", "tls/router:7447", "--robot", "sim_rt", "--time-mode", "lockstep"]
    environment: {<<: *bus, HOPPER_ZENOH_USER: motor_bridge}
    secrets: [{source: motor_bridge_password, target: motor_bridge.password}, {source: ca, target: ca.pem}]

  tracker:                       # the obstacle tracker: the course's live source (a changing world, issue 18)
    <<: *hopper
    command: ["hopper-tracker", "--connect", "tls/router:7447", "--robot", "sim_rt"]
    environment: {<<: *bus, HOPPER_ZENOH_USER: tracker}
    secrets: [{source: tracker_password, target: tracker.password}, {source: ca, target: ca.pem}]

# the deployment's credentials (hopper security init), one file each; none is in the repo
secrets:
  router_password: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/router.password"}
  recorder_password: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/recorder.password"}
  planner_password: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/planner.password"}
  estimator_password: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/estimator.password"}
  controller_password: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/controller.password"}
  sim_password: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/sim.password"}
  motor_bridge_password: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/motor_bridge.password"}
  tracker_password: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/tracker.password"}
  router_users: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/router.users"}
  ca: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/ca.pem"}
  router_key: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/router.key"}
  router_cert: {file: "${HOPPER_SECURITY_DIR:?run hopper security init and export HOPPER_SECURITY_DIR}/router.pem"}
