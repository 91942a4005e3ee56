apiVersion: apps/v1
kind: Deployment
metadata:
  name: simulator
  namespace: sagenav
  labels: { app.kubernetes.io/name: simulator, app.kubernetes.io/part-of: sagenav }
spec:
  replicas: 3
  selector:
    matchLabels: { app.kubernetes.io/name: simulator }
  template:
    metadata:
      labels: { app.kubernetes.io/name: simulator, app.kubernetes.io/part-of: sagenav }
    spec:
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001 }
      containers:
        - name: simulator
          image: sagenav:latest
          imagePullPolicy: IfNotPresent
          args: [serve, simulator]
          envFrom:
            - configMapRef: { name: sagenav }
          env:
            - { name: SAGENAV__SERVE__ADDR, value: "0.0.0.0:50051" }
            - { name: SAGENAV__HEALTH__ADDR, value: "127.0.0.1:50051" }
          ports:
            - { name: grpc, containerPort: 50051 }
          readinessProbe:
            grpc: { port: 50051 }
            periodSeconds: 5
          livenessProbe:
            grpc: { port: 50051 }
            initialDelaySeconds: 30
            periodSeconds: 10
          startupProbe:
            grpc: { port: 50051 }
            periodSeconds: 5
            failureThreshold: 60
          resources:
            requests: { cpu: 500m, memory: 512Mi }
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
  name: simulator
  namespace: sagenav
spec:
  clusterIP: None
  selector: { app.kubernetes.io/name: simulator }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc }
