apiVersion: apps/v1
kind: Deployment
metadata:
  name: planner
  namespace: sagenav
  labels: { app.kubernetes.io/name: planner, app.kubernetes.io/part-of: sagenav }
spec:
  replicas: 1
  selector:
    matchLabels: { app.kubernetes.io/name: planner }
  template:
    metadata:
      labels: { app.kubernetes.io/name: planner, app.kubernetes.io/part-of: sagenav }
    spec:
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001 }
      containers:
        - name: planner
          image: sagenav:latest
          imagePullPolicy: IfNotPresent
          args: [serve, planner]
          envFrom:
            - configMapRef: { name: sagenav }
          env:
            - { name: SAGENAV__SERVE__ADDR, value: "0.0.0.0:50053" }
            - { name: SAGENAV__HEALTH__ADDR, value: "127.0.0.1:50053" }
          ports:
            - { name: grpc, containerPort: 50053 }
          readinessProbe:
            grpc: { port: 50053 }
            periodSeconds: 5
          livenessProbe:
            grpc: { port: 50053 }
            initialDelaySeconds: 30
            periodSeconds: 10
          startupProbe:
            grpc: { port: 50053 }
            periodSeconds: 5
            failureThreshold: 60
          resources:
            requests: { cpu: "1", memory: 1Gi }
            limits: { memory: 2Gi }
          securityContext: { allowPrivilegeEscalation: false, readOnlyRootFilesystem: true }
          volumeMounts:
            - { name: models, mountPath: /var/lib/sagenav/models, readOnly: true }
      volumes:
        - name: models
          persistentVolumeClaim: { claimName: sagenav-models, readOnly: true }
---
# Headless: DNS answers with every ready pod, so clients balance per episode.
apiVersion: v1
kind: Service
metadata:
  name: planner
  namespace: sagenav
spec:
  clusterIP: None
  selector: { app.kubernetes.io/name: planner }
  ports:
    - { name: grpc, port: 50053, targetPort: grpc, appProtocol: grpc }
