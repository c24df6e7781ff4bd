# Two colde-serve pods (a StatefulSet: stable names colde-0, colde-1) sharing one ReadWriteMany
# volume, behind nginx routing on the session id's prefix (docs/service.md, "More than one
# server"). scripts/container_smoke.sh checks it against the Kubernetes API's schemas
# (kubernetes-validate --strict); it is not applied to a cluster here (none is reachable): the same
# arrangement runs as containers in that script and on loopback in tests/server/test_two_servers.py.
# It expects a Secret colde-token and an nginx of your own in front (docs/deploy.md).
#   kubectl apply -f docker/kubernetes.yaml   (after building and pushing the image as colde:latest)
apiVersion: v1
kind: PersistentVolumeClaim
metadata: { name: colde-data }
spec: { accessModes: [ReadWriteMany], resources: { requests: { storage: 20Gi } } }
---
apiVersion: apps/v1
kind: StatefulSet
metadata: { name: colde }
spec:
  serviceName: colde
  replicas: 2
  selector: { matchLabels: { app: colde } }
  template:
    metadata: { labels: { app: colde } }
    spec:
      containers:
        - name: colde
          image: colde:latest
          # the pod's ordinal names the server: colde-0 -> "s0", colde-1 -> "s1" (lowercase letters and digits)
          command: ["sh", "-c", "COLDE_SERVER_NAME=s${HOSTNAME##*-} exec colde-serve"]
          env:
            - { name: COLDE_DATA_DIR, value: /data }
            - { name: COLDE_API_TOKEN, valueFrom: { secretKeyRef: { name: colde-token, key: token } } }
          ports: [{ containerPort: 8000 }]
          readinessProbe: { httpGet: { path: /healthz, port: 8000 }, periodSeconds: 10 }
          volumeMounts: [{ name: data, mountPath: /data }]
      volumes: [{ name: data, persistentVolumeClaim: { claimName: colde-data } }]
---
# one headless Service: each pod is reachable as colde-N.colde; nginx (docker/nginx.conf with
# a_first / b_first renamed s0_first / s1_first and @A@ = colde-0.colde:8000, @B@ = colde-1.colde:8000)
# is the one entry point
apiVersion: v1
kind: Service
metadata: { name: colde }
spec: { clusterIP: None, selector: { app: colde }, ports: [{ port: 8000 }] }
