# The stack under docker compose, for several hosts: a Zenoh router (the eclipse/zenoh image) and one
# service per process from one image. Profiles: `sim` (simulated world and arm) and `lab` (real cameras
# and arm: no sim_bridge; the driver's backend and the vision sources come from configs/lab.toml).
#   docker compose --profile sim up
name: tt-stack

x-service: &service
  image: tt-stack:latest
  build: .
  depends_on: [router]
  restart: "no"
  environment:
    MUJOCO_GL: egl

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/config/router.json5"]
    volumes:
      - ./configs/compose/router.json5:/config/router.json5:ro
    ports:
      - "7447:7447"
    profiles: [sim, lab]

  sim_bridge:
    <<: *service
    command: ["python", "-m", "sim_bridge", "--config", "configs/compose/sim.toml"]
    profiles: [sim]

  wam_driver:
    <<: *service
    command: ["python", "-m", "services.wam_driver", "--config", "configs/compose/${TT_DEPLOYMENT:-sim}.toml"]
    profiles: [sim, lab]

  vision:
    <<: *service
    command: ["python", "-m", "services.vision", "--config", "configs/compose/${TT_DEPLOYMENT:-sim}.toml"]
    profiles: [sim, lab]

  planner:
    <<: *service
    command: ["python", "-m", "services.planner", "--config", "configs/compose/${TT_DEPLOYMENT:-sim}.toml"]
    profiles: [sim, lab]
