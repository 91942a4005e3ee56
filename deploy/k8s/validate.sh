#!/usr/bin/env bash
# Validates deploy/k8s/*.yaml against the Kubernetes API schemas (kubernetes-validate,
# from PyPI, strict: unknown fields are errors), then checks what the schemas cannot:
# every container has readiness and liveness probes, resource requests and a non-root
# user; every gRPC Service is headless (per-episode balancing needs each pod's address).
set -euo pipefail
cd "$(dirname "$0")"
venv=${SAGENAV_CACHE:-$HOME/.cache/sagenav}/k8s-venv
if [[ ! -x $venv/bin/kubernetes-validate ]]; then
  echo "k8s: installing kubernetes-validate into $venv" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "kubernetes-validate==1.37.0"
fi
"$venv/bin/kubernetes-validate" --strict --quiet -k 1.37.0 ./*.yaml
"$venv/bin/python" - ./*.yaml <<'PY'
import sys, yaml
bad = []
docs = [(f, d) for f in sys.argv[1:] for d in yaml.safe_load_all(open(f)) if d]
for f, d in docs:
    kind, name = d["kind"], d["metadata"]["name"]
    if kind == "Deployment":
        pod = d["spec"]["template"]["spec"]
        if not pod.get("securityContext", {}).get("runAsNonRoot"):
            bad.append(f"{f}: {name} may run as root")
        for c in pod["containers"]:
            for probe in ("readinessProbe", "livenessProbe"):
                if probe not in c:
                    bad.append(f"{f}: {name}/{c['name']} has no {probe}")
            if not c.get("resources", {}).get("requests"):
                bad.append(f"{f}: {name}/{c['name']} requests no resources")
    if kind == "Service" and any(p.get("appProtocol") == "grpc" for p in d["spec"]["ports"]):
        if d["spec"].get("clusterIP") != "None":
            bad.append(f"{f}: gRPC service {name} is not headless")
kinds = sorted({d["kind"] for _, d in docs})
for need in ("ConfigMap", "Deployment", "PersistentVolumeClaim", "Service"):
    if need not in kinds:
        bad.append(f"no {need} in deploy/k8s")
if bad:
    sys.exit("k8s: " + "\n".join(bad))
print(f"k8s: {len(docs)} resources valid ({', '.join(kinds)})")
PY
