# SageNav as one container per service on a private network.
#
#   deploy/build-images.sh        # once: base image (debootstrap) + sagenav:latest
#   docker compose up -d          # dashboard on http://127.0.0.1:8080
#   docker compose up -d --scale simulator=3 --scale policy=2
#
# The orchestrator balances simulator and policy sessions and scene graphs per episode
# over every address the service name resolves to (one per replica). Models come from the host's
# cache (`sagenav models fetch` fills it; build-images.sh runs it); episodes go to
# the `db` volume. Every setting is a SAGENAV__… variable.
#
# An external OpenAI-compatible LLM instead of the embedded one:
#   SAGENAV_LLM_URL=http://host:8000/v1 SAGENAV_PLANNER_ADDR=grpc://planner-external:50053 \
#     docker compose --profile external-llm up -d

x-sagenav: &sagenav
  image: ${SAGENAV_IMAGE:-sagenav:latest}
  init: true
  restart: unless-stopped
  networks: [sagenav]
  volumes:
    - ${SAGENAV_MODELS_DIR:-./.cache/models}:/var/lib/sagenav/models:ro
  environment: &env
    RUST_LOG: ${RUST_LOG:-info}
  healthcheck: &health
    test: ["CMD", "sagenav", "health"]
    interval: 5s
    timeout: 3s
    retries: 5
    start_period: 120s

services:
  simulator:
    <<: *sagenav
    command: ["serve", "simulator"]
    environment:
      <<: *env
      SAGENAV__SERVE__ADDR: 0.0.0.0:50051
      SAGENAV__HEALTH__ADDR: 127.0.0.1:50051

  scene-graph:
    <<: *sagenav
    command: ["serve", "scene-graph"]
    environment:
      <<: *env
      SAGENAV__SERVE__ADDR: 0.0.0.0:50052
      SAGENAV__HEALTH__ADDR: 127.0.0.1:50052

  planner:
    <<: *sagenav
    command: ["serve", "planner"]
    environment:
      <<: *env
      SAGENAV__SERVE__ADDR: 0.0.0.0:50053
      SAGENAV__HEALTH__ADDR: 127.0.0.1:50053
      SAGENAV__PLANNER__BACKEND: ${SAGENAV_PLANNER_BACKEND:-embedded}
      # One core for the LLM's kernels; the other stays with the control loop.
      SAGENAV__PLANNER__THREADS: "1"

  planner-external:
    <<: *sagenav
    profiles: [external-llm]
    command: ["serve", "planner"]
    environment:
      <<: *env
      SAGENAV__SERVE__ADDR: 0.0.0.0:50053
      SAGENAV__HEALTH__ADDR: 127.0.0.1:50053
      SAGENAV__PLANNER__BACKEND: openai
      SAGENAV__PLANNER__LLM_URL: ${SAGENAV_LLM_URL:-http://host.docker.internal:8000/v1}
      SAGENAV__PLANNER__LLM_MODEL: ${SAGENAV_LLM_MODEL:-default}
      # Passed through from the caller's environment, never stored in the image.
      SAGENAV__PLANNER__API_KEY: ${SAGENAV_LLM_API_KEY:-}

  policy:
    <<: *sagenav
    command: ["serve", "policy"]
    environment:
      <<: *env
      SAGENAV__SERVE__ADDR: 0.0.0.0:50054
      SAGENAV__HEALTH__ADDR: 127.0.0.1:50054

  orchestrator:
    <<: *sagenav
    command: ["up", "--http", "0.0.0.0:8080"]
    ports:
      - "${SAGENAV_HTTP_PORT:-8080}:8080"
    volumes:
      - ${SAGENAV_MODELS_DIR:-./.cache/models}:/var/lib/sagenav/models:ro
      - db:/var/lib/sagenav/db
    environment:
      <<: *env
      SAGENAV__SIM__ADDR: grpc://simulator:50051
      SAGENAV__PLANNER__ADDR: ${SAGENAV_PLANNER_ADDR:-grpc://planner:50053}
      SAGENAV__POLICY__ADDR: grpc://policy:50054
      SAGENAV__SCENE_GRAPH__ADDR: grpc://scene-graph:50052
      SAGENAV__STORE__PATH: /var/lib/sagenav/db/sagenav.sqlite
      SAGENAV__HEALTH__ADDR: http://127.0.0.1:8080/api/health
      SAGENAV__UP__AGENT: ${SAGENAV_AGENT:-sage-nav}
      SAGENAV__UP__WORKERS: ${SAGENAV_WORKERS:-2}
      SAGENAV__UP__IDLE: ${SAGENAV_IDLE:-false}
    depends_on:
      simulator: { condition: service_healthy }
      scene-graph: { condition: service_healthy }
      planner: { condition: service_healthy }
      policy: { condition: service_healthy }

networks:
  sagenav: {}

volumes:
  db: {}
