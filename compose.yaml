# The stack under docker compose (v2 `docker compose` or v1 `docker-compose` 1.28+): the router and one
# service per process, all from the project's one image (Dockerfile), on the host's network and loopback
# (the router listens on tls/127.0.0.1:7447; configs/compose/*.toml are overlays of configs/*.toml that
# change only the bus and the router). Secured: mutual TLS per service identity, user/password and the
# access-control rules of interfaces/graph.py. Each container gets only its own identity's files, as
# compose secrets under /run/secrets, from the directory that `tt credentials` writes (nothing secret is in
# the image). Profiles: `sim` (simulated world and arm) and `lab` (the real arm and cameras, no sim_bridge):
#   tt credentials ./credentials && docker compose --profile sim up --build
#   TT_DEPLOYMENT=lab docker compose --profile lab up
# README, "Docker compose"; tt/compose_smoke.py runs it all and checks it.

x-service: &service
  image: tt-stack:latest
  build:
    context: .
    args:
      BASE: ${TT_BASE_IMAGE:-python:3.11-slim}
      PIP_ARGS: ${TT_PIP_ARGS:-}
  network_mode: host
  restart: "no"
  stop_grace_period: 10s
  environment:
    MUJOCO_GL: egl

services:
  router:
    <<: *service
    command: ["tt", "router", "--config", "configs/compose/${TT_DEPLOYMENT:-sim}.toml"]
    secrets:
      - {source: ca, target: ca.pem}
      - {source: router_pem, target: router.pem}
      - {source: router_key, target: router.key}
      - {source: router_password, target: router.password}
      - {source: users, target: users.txt}
    profiles: [sim, lab]

  sim_bridge:
    <<: *service
    depends_on: [router]
    command: ["python", "-m", "sim_bridge", "--config", "configs/compose/${TT_DEPLOYMENT:-sim}.toml"]
    secrets:
      - {source: ca, target: ca.pem}
      - {source: sim_bridge_pem, target: sim_bridge.pem}
      - {source: sim_bridge_key, target: sim_bridge.key}
      - {source: sim_bridge_password, target: sim_bridge.password}
    profiles: [sim]

  wam_driver:
    <<: *service
    depends_on: [router]
    command: ["python", "-m", "services.wam_driver", "--config", "configs/compose/${TT_DEPLOYMENT:-sim}.toml"]
    secrets:
      - {source: ca, target: ca.pem}
      - {source: wam_driver_pem, target: wam_driver.pem}
      - {source: wam_driver_key, target: wam_driver.key}
      - {source: wam_driver_password, target: wam_driver.password}
    profiles: [sim, lab]

  vision:
    <<: *service
    depends_on: [router]
    command: ["python", "-m", "services.vision", "--config", "configs/compose/${TT_DEPLOYMENT:-sim}.toml"]
    secrets:
      - {source: ca, target: ca.pem}
      - {source: vision_pem, target: vision.pem}
      - {source: vision_key, target: vision.key}
      - {source: vision_password, target: vision.password}
    profiles: [sim, lab]

  planner:
    <<: *service
    depends_on: [router]
    command: ["python", "-m", "services.planner", "--config", "configs/compose/${TT_DEPLOYMENT:-sim}.toml"]
    secrets:
      - {source: ca, target: ca.pem}
      - {source: planner_pem, target: planner.pem}
      - {source: planner_key, target: planner.key}
      - {source: planner_password, target: planner.password}
    profiles: [sim, lab]

# The files of `tt credentials DIR` (TT_CREDENTIALS, ./credentials by default).
secrets:
  ca: {file: "${TT_CREDENTIALS:-./credentials}/ca.pem"}
  users: {file: "${TT_CREDENTIALS:-./credentials}/users.txt"}
  router_pem: {file: "${TT_CREDENTIALS:-./credentials}/router.pem"}
  router_key: {file: "${TT_CREDENTIALS:-./credentials}/router.key"}
  router_password: {file: "${TT_CREDENTIALS:-./credentials}/router.password"}
  sim_bridge_pem: {file: "${TT_CREDENTIALS:-./credentials}/sim_bridge.pem"}
  sim_bridge_key: {file: "${TT_CREDENTIALS:-./credentials}/sim_bridge.key"}
  sim_bridge_password: {file: "${TT_CREDENTIALS:-./credentials}/sim_bridge.password"}
  wam_driver_pem: {file: "${TT_CREDENTIALS:-./credentials}/wam_driver.pem"}
  wam_driver_key: {file: "${TT_CREDENTIALS:-./credentials}/wam_driver.key"}
  wam_driver_password: {file: "${TT_CREDENTIALS:-./credentials}/wam_driver.password"}
  vision_pem: {file: "${TT_CREDENTIALS:-./credentials}/vision.pem"}
  vision_key: {file: "${TT_CREDENTIALS:-./credentials}/vision.key"}
  vision_password: {file: "${TT_CREDENTIALS:-./credentials}/vision.password"}
  planner_pem: {file: "${TT_CREDENTIALS:-./credentials}/planner.pem"}
  planner_key: {file: "${TT_CREDENTIALS:-./credentials}/planner.key"}
  planner_password: {file: "${TT_CREDENTIALS:-./credentials}/planner.password"}
