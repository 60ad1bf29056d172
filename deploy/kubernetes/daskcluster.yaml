# A Dask cluster managed by the Dask Kubernetes operator (kubernetes.dask.org/v1).
apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: furnace
spec:
  worker:
    replicas: 4
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: worker
          image: furnace-wall:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["dask", "worker", "--name", "$(DASK_WORKER_NAME)", "--nthreads", "1",
                    "--dashboard", "--dashboard-address", "8788"]
          env:
            - name: NUMBA_NUM_THREADS
              value: "1"
            - name: ZARR_THREADING__MAX_WORKERS
              value: "1"
          envFrom:
            - secretRef:
                name: furnace-s3
          resources:
            requests: {cpu: "1", memory: 3Gi}
            limits: {cpu: "1", memory: 4Gi}
          ports:
            - name: http-dashboard
              containerPort: 8788
              protocol: TCP
  scheduler:
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: scheduler
          image: furnace-wall:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["dask", "scheduler"]
          ports:
            - name: tcp-comm
              containerPort: 8786
              protocol: TCP
            - name: http-dashboard
              containerPort: 8787
              protocol: TCP
          readinessProbe:
            httpGet: {port: http-dashboard, path: /health}
            initialDelaySeconds: 5
            periodSeconds: 10
    service:
      type: ClusterIP
      selector:
        dask.org/cluster-name: furnace
        dask.org/component: scheduler
      ports:
        - name: tcp-comm
          protocol: TCP
          port: 8786
          targetPort: tcp-comm
        - name: http-dashboard
          protocol: TCP
          port: 8787
          targetPort: http-dashboard
