# The orchestrator: episode runner, REST API and dashboard. One replica: it owns the
# SQLite database on its volume (Recreate, so two never write it at once).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: orchestrator
  namespace: sagenav
  labels: { app.kubernetes.io/name: orchestrator, app.kubernetes.io/part-of: sagenav }
spec:
  replicas: 1
  strategy: { type: Recreate }
  selector:
    matchLabels: { app.kubernetes.io/name: orchestrator }
  template:
    metadata:
      labels: { app.kubernetes.io/name: orchestrator, app.kubernetes.io/part-of: sagenav }
    spec:
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001 }
      containers:
        - name: orchestrator
          image: sagenav:latest
          imagePullPolicy: IfNotPresent
          args: [up, --http, "0.0.0.0:8080"]
          envFrom:
            - configMapRef: { name: sagenav }
          env:
            - { name: SAGENAV__HEALTH__ADDR, value: "http://127.0.0.1:8080/api/health" }
          ports:
            - { name: http, containerPort: 8080 }
          readinessProbe:
            httpGet: { path: /api/health, port: http }
            periodSeconds: 5
          livenessProbe:
            httpGet: { path: /api/health, port: http }
            initialDelaySeconds: 30
            periodSeconds: 10
          startupProbe:
            httpGet: { path: /api/health, port: http }
            periodSeconds: 5
            failureThreshold: 60
          resources:
            requests: { cpu: "1", memory: 1Gi }
            limits: { memory: 3Gi }
          securityContext: { allowPrivilegeEscalation: false }
          volumeMounts:
            - { name: models, mountPath: /var/lib/sagenav/models, readOnly: true }
            - { name: db, mountPath: /var/lib/sagenav/db }
      volumes:
        - name: models
          persistentVolumeClaim: { claimName: sagenav-models, readOnly: true }
        - name: db
          persistentVolumeClaim: { claimName: sagenav-db }
---
apiVersion: v1
kind: Service
metadata:
  name: orchestrator
  namespace: sagenav
spec:
  selector: { app.kubernetes.io/name: orchestrator }
  ports:
    - { name: http, port: 80, targetPort: http }
