apiVersion: apps/v1
kind: Deployment
metadata:
  name: policy
  namespace: sagenav
  labels: { app.kubernetes.io/name: policy, app.kubernetes.io/part-of: sagenav }
spec:
  replicas: 2
  selector:
    matchLabels: { app.kubernetes.io/name: policy }
  template:
    metadata:
      labels: { app.kubernetes.io/name: policy, app.kubernetes.io/part-of: sagenav }
    spec:
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001 }
      containers:
        - name: policy
          image: sagenav:latest
          imagePullPolicy: IfNotPresent
          args: [serve, policy]
          envFrom:
            - configMapRef: { name: sagenav }
          env:
            - { name: SAGENAV__SERVE__ADDR, value: "0.0.0.0:50054" }
            - { name: SAGENAV__HEALTH__ADDR, value: "127.0.0.1:50054" }
          ports:
            - { name: grpc, containerPort: 50054 }
          readinessProbe:
            grpc: { port: 50054 }
            periodSeconds: 5
          livenessProbe:
            grpc: { port: 50054 }
            initialDelaySeconds: 30
            periodSeconds: 10
          startupProbe:
            grpc: { port: 50054 }
            periodSeconds: 5
            failureThreshold: 60
          resources:
            requests: { cpu: 500m, memory: 256Mi }
            limits: { memory: 1Gi }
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
  name: policy
  namespace: sagenav
spec:
  clusterIP: None
  selector: { app.kubernetes.io/name: policy }
  ports:
    - { name: grpc, port: 50054, targetPort: grpc, appProtocol: grpc }
