apiVersion: v1
kind: Namespace
metadata:
  name: sagenav
  labels:
    app.kubernetes.io/part-of: sagenav
