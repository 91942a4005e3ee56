# Settings every SageNav container reads (SAGENAV__… as on the command line).
apiVersion: v1
kind: ConfigMap
metadata:
  name: sagenav
  namespace: sagenav
data:
  RUST_LOG: info
  SAGENAV__MODELS__DIR: /var/lib/sagenav/models
  SAGENAV__PLANNER__BACKEND: embedded
  SAGENAV__PLANNER__THREADS: "1"
  # Headless services: the name resolves to every ready pod, and the orchestrator
  # balances sessions per episode over them.
  SAGENAV__SIM__ADDR: grpc://simulator.sagenav.svc.cluster.local:50051
  SAGENAV__PLANNER__ADDR: grpc://planner.sagenav.svc.cluster.local:50053
  SAGENAV__POLICY__ADDR: grpc://policy.sagenav.svc.cluster.local:50054
  SAGENAV__SCENE_GRAPH__ADDR: grpc://scene-graph.sagenav.svc.cluster.local:50052
  SAGENAV__STORE__PATH: /var/lib/sagenav/db/sagenav.sqlite
  SAGENAV__UP__WORKERS: "2"
---
# The model cache (MiniLM, the Gemma GGUF): filled once from a machine that ran
# `sagenav models fetch`, e.g. `kubectl cp .cache/models sagenav/<pod>:/var/lib/sagenav/models`.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sagenav-models
  namespace: sagenav
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests:
      storage: 2Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sagenav-db
  namespace: sagenav
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 5Gi
