# The tile server over the batch's stores in the object store, behind a ClusterIP service.
# Probes on its health endpoint; read-only, so any number of replicas can serve.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: furnace-tiles
  labels: {app.kubernetes.io/name: furnace-tiles}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: furnace-tiles}
  template:
    metadata:
      labels: {app.kubernetes.io/name: furnace-tiles}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: tiles
          image: furnace-wall:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve", "s3://furnaces/stores/bf2.zarr", "--host", "0.0.0.0", "--port", "8000"]
          envFrom:
            - secretRef:
                name: furnace-s3
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          readinessProbe:
            httpGet: {port: http, path: /healthz}
            initialDelaySeconds: 5
            periodSeconds: 10
          livenessProbe:
            httpGet: {port: http, path: /healthz}
            initialDelaySeconds: 20
            periodSeconds: 30
            failureThreshold: 3
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: furnace-tiles
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: furnace-tiles}
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
